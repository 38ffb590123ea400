"""The loop-shaping controller family the agents tune (``docs/controller.md``).

The agent picks design knobs; Python computes the gain so that the loop crosses 0 dB
exactly at ``omega_L``::

    K(s) = Kp * Ki(s) [* Kl(s)]
    Ki(s) = (beta_b s + omega_L) / (s sqrt(beta_b^2 + 1))      |Ki(j omega_L)| = 1
    Kl(s) = (beta_l s + omega_L) / (s + beta_l omega_L)        |Kl(j omega_L)| = 1
    Kp    = ±1 / |G(j omega_L)|

>>> from controlagent.control.plant import parse_plant
>>> k = loop_shaping(parse_plant("19.95/(s+0.3897)"), omega_l=2.0, beta_b=3.16)
>>> round(float(abs(k.response(2.0) * parse_plant("19.95/(s+0.3897)").response(2.0))), 12)
1.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from controlagent.errors import ControllerError
from controlagent.catalog.limits import MAX_BETA, MAX_DEGREE, MAX_OMEGA, MIN_OMEGA
from controlagent.control.parse import Parser
from controlagent.control.plant import Plant, as_plant, system_coeffs
from controlagent.control.rational import Rational, check_coeffs, trim


@dataclass(frozen=True)
class Controller(Rational):
    """A controller ``K(s) = num(s)/den(s)``; ``params`` records the knobs that built it.

    Examples
    --------
    >>> k = Controller.from_coeffs([2, 2], [1, 0])
    >>> str(k), k.to_control().den[0][0].tolist()
    ('(2s + 2)/(s)', [1.0, 0.0])
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    params: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_coeffs(cls, num: Sequence[float], den: Sequence[float]) -> "Controller":
        """A user-given K(s); it must be finite, nonzero and proper."""
        try:
            n = trim(check_coeffs("controller num", num))
            d = trim(check_coeffs("controller den", den))
        except ValueError as exc:
            raise ControllerError(str(exc)) from None
        if not np.any(d):
            raise ControllerError("controller denominator is zero")
        if not np.any(n):
            raise ControllerError("controller numerator is zero")
        if n.size > d.size:
            raise ControllerError(
                f"improper controller: numerator degree {n.size - 1} exceeds denominator degree {d.size - 1}"
            )
        if d.size - 1 > MAX_DEGREE:
            raise ControllerError(f"controller denominator degree {d.size - 1} is above the limit of {MAX_DEGREE}")
        return cls(tuple(float(x) for x in n), tuple(float(x) for x in d))

    def zpk(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Zeros, poles and gain (``K = k prod(s - z) / prod(s - p)``)."""
        return self.zeros, self.poles, self.num[0] / self.den[0]

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly ``{"num": [...], "den": [...]}``."""
        return {"num": list(self.num), "den": list(self.den)}


def gain_sign(plant: Plant) -> float:
    """Sign of Kp that makes the closed-loop constant term positive (``docs/controller.md``).

    With the integrator in K the constant term is proportional to ``Kp * num(0)``
    (denominator monic), so Kp takes the sign of the numerator's lowest nonzero
    coefficient — also for ``A/(s - p)``, whose negative DC gain comes from the pole.
    """
    nz = [c for c in plant.num if c != 0]
    return 1.0 if nz[-1] > 0 else -1.0


def loop_shaping(
    plant: Plant | Any, omega_l: float, beta_b: float, beta_l: float | None = None
) -> Controller:
    """Build ``K = Kp Ki [Kl]`` with the loop crossing 0 dB at ``omega_l``.

    Parameters
    ----------
    plant : Plant
        Or anything :func:`controlagent.control.plant.as_plant` accepts (text, ``(num, den)``,
        a python-control or scipy system).
    omega_l : float
        Target crossover frequency in rad/s, > 0.
    beta_b : float
        Integral boost shape, >= 0; larger adds phase at crossover, smaller adds
        low-frequency gain.
    beta_l : float, optional
        Lead ratio, >= 1; omitted for the PI-only structure. At exactly 1 the lead is
        the identity, so K(s) is the minimal PI (no pole/zero pair that cancels).

    Examples
    --------
    >>> k = loop_shaping("19.95/(s+0.3897)", omega_l=3, beta_b=3.16)
    >>> sorted(k.params), round(k.params["Kp"], 4)
    (['Kp', 'beta_b', 'omega_L'], 0.1516)
    >>> loop_shaping("1/(s*(s+1))", omega_l=1, beta_b=2, beta_l=1).den   # a trivial lead: a PI
    (1.0, 0.0)
    """
    for name, v in (("omega_L", omega_l), ("beta_b", beta_b)) + ((("beta_l", beta_l),) if beta_l is not None else ()):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ControllerError(f"{name} = {v!r} is not a finite number")
    if omega_l <= 0:
        raise ControllerError(f"omega_L must be positive, got {omega_l:g}")
    if not MIN_OMEGA <= omega_l <= MAX_OMEGA:
        raise ControllerError(f"omega_L = {omega_l:g} is outside [{MIN_OMEGA:g}, {MAX_OMEGA:g}] rad/s")
    if beta_b < 0:
        raise ControllerError(f"beta_b must be >= 0, got {beta_b:g}")
    if beta_l is not None and beta_l < 1:
        raise ControllerError(f"beta_l must be >= 1, got {beta_l:g}")
    plant = as_plant(plant)
    if max(beta_b, beta_l or 0.0) > MAX_BETA:
        raise ControllerError(f"beta_b and beta_l must be at most {MAX_BETA:g}")
    g = abs(complex(np.polyval(plant.num, 1j * omega_l) / np.polyval(plant.den, 1j * omega_l)))
    if not math.isfinite(g) or g == 0:
        raise ControllerError(f"|G(j{omega_l:g})| is {g:g}: omega_L sits on a plant pole or zero")
    kp = gain_sign(plant) / g
    norm = math.sqrt(beta_b * beta_b + 1.0)
    num = np.array([beta_b, omega_l]) * (kp / norm)
    den = np.array([1.0, 0.0])
    params = {"omega_L": float(omega_l), "beta_b": float(beta_b)}
    if beta_l is not None:
        if beta_l != 1:  # beta_l = 1 is no lead: Kl = (s + omega_L)/(s + omega_L), left out, not cancelled
            num = np.polymul(num, [beta_l, omega_l])
            den = np.polymul(den, [1.0, beta_l * omega_l])
        params["beta_l"] = float(beta_l)
    params["Kp"] = float(kp)
    return Controller(tuple(float(x) for x in trim(num)), tuple(float(x) for x in den), params)


def as_controller(obj: Any) -> Controller:
    """A :class:`Controller` from text, ``(num, den)``, or a python-control / scipy system.

    Examples
    --------
    >>> as_controller("2(s+1)/s").num
    (2.0, 2.0)
    >>> import control as ct
    >>> as_controller(ct.tf([1, 3], [1, 0])).den
    (1.0, 0.0)
    """
    if isinstance(obj, Controller):
        return obj
    if isinstance(obj, str):
        value = Parser(obj).parse()
        if value.delay:
            raise ControllerError("a controller cannot hold a delay")
        return Controller.from_coeffs(trim(value.num), trim(value.den))
    try:
        num, den, delay = system_coeffs(obj, "controller")
    except ValueError as exc:
        raise ControllerError(str(exc)) from None
    if delay:
        raise ControllerError("a controller cannot hold a delay")
    return Controller.from_coeffs(num, den)
