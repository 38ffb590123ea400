"""Rational functions of ``s``: the polynomials, checks and Padé model a plant and a controller share.

Coefficients are highest power first. :class:`Rational` is the base of
:class:`~controlagent.control.plant.Plant` and :class:`~controlagent.control.loopshape.Controller`
(frequency response, poles and zeros, a readable form, python-control and scipy
conversions); :func:`check_coeffs` and :func:`check_magnitudes` refuse what the
evaluator cannot trust; :func:`pade` models a delay.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import numpy as np

from controlagent.errors import PlantError
from controlagent.catalog.limits import MAX_COEFF, MIN_COEFF


def trim(coeffs: np.ndarray) -> np.ndarray:
    """Drop leading (highest-power) zero coefficients, keeping at least one entry."""
    nz = np.flatnonzero(coeffs)
    return coeffs[nz[0]:] if nz.size else coeffs[-1:]


def lpad(p: np.ndarray, size: int) -> np.ndarray:
    """Left-pad coefficients with zeros to ``size`` (same polynomial, more leading zeros)."""
    return p if p.size == size else np.concatenate([np.zeros(size - p.size), p])


def check_coeffs(name: str, values: Iterable[Any]) -> np.ndarray:
    """Turn a list of numbers into a float array, rejecting non-numbers and NaN/inf."""
    out = []
    for i, v in enumerate(values):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise PlantError(f"coefficient {name}[{i}] = {str(v)[:40]!r} is not a number")
        try:
            value = float(v)
        except OverflowError:
            raise PlantError(f"coefficient {name}[{i}] is too large to be a float") from None
        if not math.isfinite(value):
            raise PlantError(f"coefficient {name}[{i}] = {value} is not finite")
        out.append(value)
    if not out:
        raise PlantError(f"{name} has no coefficients")
    return np.asarray(out, dtype=float)


class Rational:
    """What a plant and a controller share: ``num(s)/den(s) * exp(-delay s)``, highest power first.

    Subclasses are frozen dataclasses with ``num`` and ``den`` tuples (and a ``delay``);
    this base gives them the frequency response, poles and zeros, a readable form and
    the conversions to python-control and :mod:`scipy.signal`.
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float = 0.0

    @property
    def poles(self) -> np.ndarray:
        """Roots of the denominator."""
        return np.roots(self.den) if len(self.den) > 1 else np.array([], dtype=complex)

    @property
    def zeros(self) -> np.ndarray:
        """Roots of the numerator."""
        return np.roots(self.num) if len(self.num) > 1 else np.array([], dtype=complex)

    def response(self, w: np.ndarray | float) -> np.ndarray:
        """Exact frequency response at ``s = jw``, delay included."""
        jw = 1j * np.asarray(w, dtype=float)
        value = np.polyval(self.num, jw) / np.polyval(self.den, jw)
        return value * np.exp(-jw * self.delay) if self.delay else value

    def _rational(self, pade_order: int | None) -> tuple[np.ndarray, np.ndarray]:
        num, den = np.asarray(self.num, dtype=float), np.asarray(self.den, dtype=float)
        if not self.delay:
            return num, den
        if pade_order is None:
            raise ValueError(f"{self} has a delay of {self.delay:g} s, which a rational transfer function cannot "
                             "hold; pass pade_order=N for a Pade model of it")
        pn, pd = pade(self.delay, pade_order)
        return np.polymul(num, pn), np.polymul(den, pd)

    def to_control(self, pade_order: int | None = None) -> Any:
        """A python-control ``TransferFunction`` (a delay needs ``pade_order``: python-control has none).

        >>> from controlagent.control.plant import parse_plant
        >>> g = parse_plant("19.95/(s+0.3897)").to_control()
        >>> type(g).__name__, g.num[0][0].tolist(), g.den[0][0].tolist()
        ('TransferFunction', [19.95], [1.0, 0.3897])
        """
        import control

        return control.tf(*self._rational(pade_order))

    def to_scipy(self, pade_order: int | None = None) -> Any:
        """A :class:`scipy.signal.TransferFunction` (a delay needs ``pade_order``, as in :meth:`to_control`).

        >>> from controlagent.control.plant import parse_plant
        >>> parse_plant("2/(s+1)").to_scipy().den.tolist()
        [1.0, 1.0]
        """
        from scipy import signal

        return signal.TransferFunction(*self._rational(pade_order))

    def __str__(self) -> str:
        text = f"({poly_to_str(self.num)})/({poly_to_str(self.den)})"
        return text + (f"*exp(-{self.delay:g}s)" if self.delay else "")


def check_magnitudes(num: np.ndarray, den: np.ndarray, error: type[Exception]) -> None:
    """Refuse coefficients (denominator monic) outside [MIN_COEFF, MAX_COEFF] in magnitude."""
    for name, values in (("numerator", num), ("denominator", den)):
        mags = np.abs(values[values != 0])
        if mags.size and mags.max() > MAX_COEFF:
            raise error(f"a {name} coefficient is {mags.max():.3g} (denominator monic), above the "
                        f"{MAX_COEFF:g} limit; rescale time or gain")
        if mags.size and mags.min() < MIN_COEFF:
            raise error(f"a {name} coefficient is {mags.min():.3g} (denominator monic), below the "
                        f"{MIN_COEFF:g} limit; drop it or rescale time or gain")


def poly_to_str(coeffs: Sequence[float], var: str = "s", digits: int = 6) -> str:
    """Readable polynomial, e.g. ``s^2 + 14.2s + 40`` (coefficients in ``digits`` significant digits)."""
    deg = len(coeffs) - 1
    terms: list[str] = []
    for i, c in enumerate(coeffs):
        p = deg - i
        if c == 0 and deg > 0:
            continue
        mag = abs(c)
        coef = "" if (mag == 1 and p > 0) else f"{mag:.{digits}g}"
        power = "" if p == 0 else (var if p == 1 else f"{var}^{p}")
        body = f"{coef}{power}" or "1"
        sign = "-" if c < 0 else "+"
        terms.append(f"{'-' if sign == '-' else ''}{body}" if not terms else f" {sign} {body}")
    return "".join(terms) or "0"


def pade(delay: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Padé approximation of ``exp(-delay s)`` as (num, den), highest power first.

    First order: ``(1 - 0.05 s)/(1 + 0.05 s)``, scaled to a monic denominator.

    >>> n, d = pade(0.1, 1)
    >>> n.tolist(), d.tolist()
    ([-1.0, 20.0], [1.0, 20.0])
    """
    if order < 1:
        raise ValueError("Padé order must be >= 1")
    c = [math.factorial(2 * order - k) * math.factorial(order)
         / (math.factorial(2 * order) * math.factorial(k) * math.factorial(order - k)) for k in range(order + 1)]
    num = np.array([c[k] * (-delay) ** k for k in range(order, -1, -1)])
    den = np.array([c[k] * delay ** k for k in range(order, -1, -1)])
    return num / den[0], den / den[0]
