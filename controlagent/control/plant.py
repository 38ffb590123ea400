"""Plants: ``G(s) = num(s)/den(s) * exp(-delay*s)``, parsed safely and classified.

Engineers type plants the way they write them on paper::

    >>> from controlagent.control.plant import parse_plant
    >>> g = parse_plant("8.79*exp(-0.14s)/(s+4)")
    >>> g.num, g.den, g.delay
    ((8.79,), (1.0, 4.0), 0.14)
    >>> g.agent
    5

Parsing (:mod:`controlagent.control.parse`) is a small recursive-descent parser over rational
functions of ``s``; user text is never evaluated as code. Errors name the problem and
the 1-based column. What plants share with controllers (polynomials, coefficient
checks, the Padé model) is in :mod:`controlagent.control.rational`.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from controlagent.errors import PlantError
from controlagent.catalog.limits import MAX_DEGREE, MAX_DELAY, MAX_PLANT_TEXT
from controlagent.control.parse import Parser, is_keyed, parse_keyed
from controlagent.control.rational import Rational, check_coeffs, check_magnitudes, trim


#: Agent numbers and the plant class each one designs for (``docs/design-loop.md``).
AGENT_CLASSES: dict[int, str] = {
    1: "first-order stable",
    2: "first-order unstable",
    3: "second-order stable",
    4: "second-order unstable",
    5: "first-order with delay",
    6: "higher-order",
}


@dataclass(frozen=True)
class Plant(Rational):
    """A SISO plant ``num(s)/den(s) * exp(-delay s)`` with a monic denominator.

    Coefficients are highest power first. Construct with :meth:`from_coeffs` (which
    validates and normalises), :func:`parse_plant`, or :func:`controlagent.as_plant`
    from python-control and scipy systems.

    Examples
    --------
    >>> Plant.from_coeffs([2], [2, 1], delay=0.1)
    Plant(num=(1.0,), den=(1.0, 0.5), delay=0.1)
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float = 0.0

    def __post_init__(self) -> None:
        """Check the invariants :meth:`from_coeffs` establishes, for a Plant built directly."""
        for name in ("num", "den"):
            values = getattr(self, name)
            if not isinstance(values, tuple) or not values:
                raise PlantError(f"Plant.{name} must be a non-empty tuple of numbers; use Plant.from_coeffs")
            for i, v in enumerate(values):
                if isinstance(v, bool) or not isinstance(v, float) or not math.isfinite(v):
                    raise PlantError(f"Plant.{name}[{i}] = {v!r} is not a finite float; use Plant.from_coeffs")
        if len(self.den) < 2 or self.den[0] != 1.0:
            raise PlantError("Plant.den must be monic with degree at least 1; use Plant.from_coeffs")
        if len(self.num) > len(self.den) or self.num[0] == 0.0 and len(self.num) > 1:
            raise PlantError(f"improper or untrimmed plant: numerator {self.num} over denominator {self.den}; "
                             "use Plant.from_coeffs")
        if all(v == 0.0 for v in self.num):
            raise PlantError("the numerator is zero: the plant has no input-output path")
        if len(self.den) - 1 > MAX_DEGREE:
            raise PlantError(f"denominator degree {len(self.den) - 1} is above the limit of {MAX_DEGREE}")
        check_magnitudes(np.asarray(self.num), np.asarray(self.den), PlantError)
        if isinstance(self.delay, bool) or not isinstance(self.delay, (int, float)) \
                or not (math.isfinite(self.delay) and 0 <= self.delay <= MAX_DELAY):
            raise PlantError(f"Plant.delay = {self.delay!r} must be a number of seconds within [0, {MAX_DELAY:g}]")

    @classmethod
    def from_coeffs(cls, num: Sequence[float], den: Sequence[float], delay: float = 0.0) -> "Plant":
        """Validate coefficients, trim leading zeros and scale the denominator to monic."""
        n = trim(check_coeffs("num", num))
        d = trim(check_coeffs("den", den))
        if not np.any(d):
            raise PlantError("the denominator is zero")
        if not np.any(n):
            raise PlantError("the numerator is zero: the plant has no input-output path")
        if isinstance(delay, (bool, np.bool_)) or not isinstance(delay, (int, float, np.integer, np.floating)):
            raise PlantError(f"delay {str(delay)[:40]!r} is not a number")
        try:
            delay = float(delay)
        except OverflowError:
            raise PlantError("the delay is too large to be a float") from None
        if not math.isfinite(delay):
            raise PlantError(f"delay {delay!r} is not finite")
        if delay < 0:
            raise PlantError(f"negative delay {delay:g} s: a plant cannot respond before its input")
        if delay > MAX_DELAY:
            raise PlantError(f"delay {delay:g} s is longer than the {MAX_DELAY:g} s limit")
        if d.size - 1 > MAX_DEGREE:
            raise PlantError(f"denominator degree {d.size - 1} is above the limit of {MAX_DEGREE}")
        if n.size > d.size:
            raise PlantError(
                f"improper plant: numerator degree {n.size - 1} exceeds denominator degree {d.size - 1}"
            )
        if d.size == 1:
            raise PlantError("the plant is a static gain (denominator degree 0): there are no dynamics to design for")
        lead = d[0]
        n, d = n / lead, d / lead
        if not (np.all(np.isfinite(n)) and np.all(np.isfinite(d))):
            raise PlantError("coefficients overflow when the denominator is made monic")
        check_magnitudes(n, d, PlantError)
        return cls(tuple(float(x) for x in n), tuple(float(x) for x in d), delay)

    @property
    def order(self) -> int:
        """Degree of the denominator."""
        return len(self.den) - 1

    @property
    def is_stable(self) -> bool:
        """True when every open-loop pole lies strictly in the left half-plane."""
        return bool(np.all(self.poles.real < 0))

    @property
    def stability(self) -> str:
        """``stable`` (every pole left of the axis), ``marginal`` (some on it, none right) or ``unstable``.

        >>> parse_plant("1/(s*(s+1))").stability, parse_plant("1/(s-2)").stability
        ('marginal', 'unstable')
        """
        if self.is_stable:
            return "stable"
        poles = self.poles
        tol = 1e-9 * max(1.0, *(abs(p) for p in poles))
        return "unstable" if any(p.real > tol for p in poles) else "marginal"

    @property
    def agent(self) -> int:
        """The task-specific agent (1-6) for this plant (see ``docs/design-loop.md``)."""
        return classify(self)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``{"num": [...], "den": [...], "delay": x}``."""
        return {"num": list(self.num), "den": list(self.den), "delay": self.delay}


def classify(plant: Plant) -> int:
    """Agent number for a plant: order, pole locations and delay decide (``docs/design-loop.md``).

    Second-order plants with delay have no dedicated agent; they go to the general
    higher-order agent (6), whose lead-plus-PI structure covers them.
    """
    if plant.order == 1:
        if plant.delay > 0:
            return 5
        return 1 if plant.poles[0].real < 0 else 2
    if plant.order == 2 and plant.delay == 0:
        return 3 if plant.is_stable else 4
    return 6


# --------------------------------------------------------------------------- parsing

def plant_from_mapping(obj: Any) -> Plant:
    """Plant from a mapping with ``num``, ``den`` and optional ``delay`` (or ``tau``)."""
    if not isinstance(obj, dict):
        raise PlantError("a JSON plant must be an object with num and den")
    for key in ("num", "den"):
        if key not in obj:
            raise PlantError(f"JSON plant is missing {key!r}")
        if not isinstance(obj[key], list):
            raise PlantError(f"JSON plant {key!r} must be a list of numbers")
    delay = obj.get("delay", obj.get("tau", 0.0))
    return Plant.from_coeffs(obj["num"], obj["den"], 0.0 if delay is None else delay)


def parse_plant(text: str) -> Plant:
    """Parse a plant from an expression, ``num=[..] den=[..] delay=..``, or JSON.

    Examples
    --------
    >>> parse_plant("10/((s+1)(s-2))").den
    (1.0, -1.0, -2.0)
    >>> parse_plant("num=[225] den=[1 14.2 46 40]").agent
    6
    >>> parse_plant('{"num": [1], "den": [1, 2], "delay": 0.1}').delay
    0.1
    """
    if not isinstance(text, str):
        raise PlantError("a plant description must be text")
    stripped = text.strip()
    if not stripped:
        raise PlantError("empty plant description")
    if len(stripped) > MAX_PLANT_TEXT:
        raise PlantError(f"the plant description has {len(stripped)} characters, more than the {MAX_PLANT_TEXT} limit")
    if stripped.startswith("{"):
        try:
            obj = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise PlantError(f"invalid JSON plant: {exc.msg} at column {exc.colno}") from None
        except ValueError as exc:  # an integer longer than Python's int-string limit (4,300 digits)
            raise PlantError(f"invalid JSON plant: {' '.join(str(exc).split())[:120]}") from None
        except RecursionError:
            raise PlantError("invalid JSON plant: nested too deeply") from None
        return plant_from_mapping(obj)
    if is_keyed(stripped):
        return Plant.from_coeffs(*parse_keyed(stripped))
    with np.errstate(all="ignore"):  # an overflow shows up as a non-finite coefficient, refused below
        value = Parser(text).parse()
    if value.delay < 0:
        raise PlantError(f"negative delay {value.delay:g} s (exp with a positive exponent): a plant cannot respond before its input")
    return Plant.from_coeffs(trim(value.num), trim(value.den), round(value.delay, 15))


# --------------------------------------------------------------------------- other libraries' systems

def _denoised(coeffs: Any) -> list[float]:
    """Coefficients of a converted system with round-off residue (below 1e-12 of the largest) set to 0.

    A state-space or zero-pole system turned into a transfer function leaves terms like
    ``8.9e-16`` where the exact coefficient is zero; they are not part of the system.
    """
    values = np.asarray(coeffs, dtype=float)
    scale = float(np.max(np.abs(values))) if values.size else 0.0
    return [0.0 if abs(v) < 1e-12 * scale else float(v) for v in values]


def _exact(coeffs: Any) -> list[float]:
    """The coefficients of a transfer function the caller wrote, unchanged (their limits are checked later)."""
    return [float(v) for v in np.asarray(coeffs, dtype=float)]


def system_coeffs(obj: Any, what: str = "plant") -> tuple[Any, Any, float]:
    """``(num, den, delay)`` of a tuple or a SISO python-control / :mod:`scipy.signal` system.

    Only objects of libraries the caller has already imported are recognised, so this
    module imports neither. Raises :class:`TypeError` for anything else and
    :class:`ValueError` for MIMO or discrete-time systems.
    """
    if isinstance(obj, (tuple, list)):
        if len(obj) not in (2, 3):
            raise TypeError(f"a {what} given as a tuple must be (num, den) or (num, den, delay), got {len(obj)} items")
        num, den = (np.atleast_1d(np.asarray(c, dtype=object)) for c in obj[:2])
        if num.ndim != 1 or den.ndim != 1:
            raise ValueError(f"{what} coefficients must be flat lists of numbers (a MIMO system is not supported)")
        return list(num), list(den), obj[2] if len(obj) == 3 else 0.0
    control = sys.modules.get("control")
    if control is not None and isinstance(obj, control.LTI):
        if obj.ninputs != 1 or obj.noutputs != 1:
            raise ValueError(f"the {what} is MIMO ({obj.noutputs} outputs, {obj.ninputs} inputs); give a SISO system")
        if obj.isdtime(strict=True):
            raise ValueError(f"the {what} is a discrete-time system (dt={obj.dt}); give a continuous-time one")
        if isinstance(obj, control.TransferFunction):  # coefficients as given, every one kept
            return _exact(obj.num[0][0]), _exact(obj.den[0][0]), 0.0
        obj = control.tf(obj)  # a conversion: its round-off residue is not part of the system
        return _denoised(obj.num[0][0]), _denoised(obj.den[0][0]), 0.0
    signal = sys.modules.get("scipy.signal")
    if signal is not None and isinstance(obj, (signal.lti, signal.dlti)):
        if isinstance(obj, signal.dlti):
            raise ValueError(f"the {what} is a discrete-time scipy system (dt={obj.dt}); give a continuous-time one")
        tf = obj.to_tf()
        if np.ndim(tf.num) != 1 or np.ndim(tf.den) != 1:
            raise ValueError(f"the {what} has several outputs or inputs; give a SISO system")
        clean = _exact if isinstance(obj, signal.TransferFunction) else _denoised
        return clean(tf.num), clean(tf.den), 0.0
    raise TypeError(f"cannot make a {what} from an object of type {type(obj).__name__!r}: give text like '1/(s+1)', (num, den), "
                    "(num, den, delay), a python-control TransferFunction or a scipy.signal lti")


def as_plant(obj: Any, delay: float | None = None) -> Plant:
    """A :class:`Plant` from text, ``(num, den[, delay])``, or a python-control / scipy system.

    Parameters
    ----------
    obj : str, tuple, Plant, control.TransferFunction, control.StateSpace or scipy.signal.lti
        A SISO continuous-time system.
    delay : float, optional
        Input delay in seconds, for systems that cannot hold one (python-control, scipy).

    Examples
    --------
    >>> import control as ct
    >>> as_plant(ct.tf([8.79], [1, 4]), delay=0.14).agent
    5
    >>> as_plant(([1], [1, 2], 0.5))
    Plant(num=(1.0,), den=(1.0, 2.0), delay=0.5)
    >>> try:
    ...     as_plant(ct.tf([[[1]], [[2]]], [[[1, 1]], [[1, 2]]]))
    ... except ValueError as exc:
    ...     print(exc)
    the plant is MIMO (2 outputs, 1 inputs); give a SISO system
    """
    if isinstance(obj, Plant):
        plant = obj
    elif isinstance(obj, str):
        plant = parse_plant(obj)
    else:
        try:
            plant = Plant.from_coeffs(*system_coeffs(obj, "plant"))
        except ValueError as exc:
            raise PlantError(str(exc)) from None
    if delay is None:
        return plant
    if plant.delay:
        raise PlantError(f"the plant already has a delay of {plant.delay:g} s; do not also pass delay={delay!r}")
    return Plant.from_coeffs(plant.num, plant.den, delay)
