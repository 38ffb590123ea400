"""Normalising the numbers and names the library API is given, before any work starts.

Callers of :func:`controlagent.design` pass whatever their code has at hand: numpy
scalars, :class:`fractions.Fraction`, plain ints. Each number is turned into a plain
``float`` (or ``int``) here, so that traces and JSON reports can hold it, and what is
not a number (a bool, a string, a non-integral seed, an empty backend name) is refused
with an :class:`ArgumentError` naming the argument.

>>> import numpy as np
>>> from fractions import Fraction
>>> real("pm", np.float32(60)), real("ts", Fraction(1, 2))
(60.0, 0.5)
>>> whole("seed", np.int64(3), 0, 10)
3
>>> whole("seed", 1.5, 0, 10)
Traceback (most recent call last):
...
controlagent.arguments.ArgumentError: seed must be a whole number, got 1.5
"""

from __future__ import annotations

import math
import numbers
from typing import Any

from controlagent.errors import ControlAgentError


class ArgumentError(ControlAgentError):
    """An argument of the library API has the wrong type or is out of range."""


def _is_bool(value: Any) -> bool:
    return isinstance(value, bool) or type(value).__name__ == "bool_"


def finite_number(value: Any) -> bool:
    """True for a finite int or float as JSON gives them (a bool is not a number here).

    >>> finite_number(2), finite_number(0.5), finite_number(True), finite_number(float("nan")), finite_number("1")
    (True, True, False, False, False)
    """
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def real(name: str, value: Any) -> float:
    """`value` as a float: ints, floats, numpy scalars and Fractions; never bools or strings."""
    if _is_bool(value) or not isinstance(value, numbers.Real):
        raise ArgumentError(f"{name} must be a number, got {type(value).__name__} {str(value)[:40]!r}")
    try:
        return float(value)
    except (OverflowError, ValueError, TypeError):
        raise ArgumentError(f"{name} is too large to be a float") from None


def optional_real(name: str, value: Any) -> float | None:
    """:func:`real`, with None passed through."""
    return None if value is None else real(name, value)


def whole(name: str, value: Any, low: int, high: int) -> int:
    """`value` as an int within [low, high]; an integral float or Fraction is accepted, 1.5 is not."""
    number = real(name, value)
    if not math.isfinite(number) or number != math.floor(number):
        raise ArgumentError(f"{name} must be a whole number, got {value!r}")
    exact = int(value) if isinstance(value, numbers.Integral) else int(number)
    if not low <= exact <= high:
        raise ArgumentError(f"{name} must be within [{low}, {high}], got {exact}")
    return exact


def name(argument: str, value: Any) -> str | None:
    """A backend option given as text: None, or a non-empty string without surrounding blanks."""
    if value is None:
        return None
    if hasattr(value, "__fspath__") and argument in ("model", "adapter"):
        value = str(value.__fspath__())
    if not isinstance(value, str):
        raise ArgumentError(f"{argument} must be a string, got {type(value).__name__}")
    if not value.strip():
        raise ArgumentError(f"{argument} must not be empty (leave it out for the default)")
    return value


def window(value: Any) -> Any:
    """A settling window given as ``(min, max)`` with each end made a float; text is passed through."""
    if isinstance(value, str):
        return value
    try:
        low, high = value
    except (TypeError, ValueError):
        raise ArgumentError(f"ts must be (min, max) or 'min:max' in seconds, got {str(value)[:60]!r}") from None
    return real("ts[0]", low), real("ts[1]", high)


def requirement_arguments(pm: Any, ts: Any, sse: Any, gm: Any, overshoot: Any) -> tuple[Any, ...]:
    """``(pm, ts, sse, gm, overshoot)`` of :func:`controlagent.control.requirements.requirements`, numbers made floats."""
    return (real("pm", pm), window(ts), optional_real("sse", sse), optional_real("gm", gm),
            optional_real("overshoot", overshoot))
