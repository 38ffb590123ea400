"""A frequency-domain PID tuner: our approximation of the paper's pidtune baseline.

The paper compares against a commercial PID tuner that is given the target phase margin
and a crossover ``wc = C / Ts`` with ``C ~ U(3, 5)`` and ``Ts`` drawn inside the task's
settling window (the phase margin only, for higher-order plants). This module is an
independent stand-in with the same inputs; its numbers are ours, not the tool's.

At one crossover the design is closed form. The loop must satisfy
``G(j wc) C(j wc) = 1`` at the angle ``-180 + PM``, which fixes ``Z = C(j wc)``; with
``C(s) = Kp + Ki/s + Kd s/(Tf s + 1)``:

* **PI** (``Kd = 0``): ``Kp = Re Z``, ``Ki = -wc Im Z``. Used when it places the integral
  corner ``Ki/Kp`` no more than ``integral_ratio`` times below ``wc`` (a slower integral
  leaves a long settling tail).
* **PID with filter** otherwise: the integral corner is fixed at ``wc/integral_ratio``
  and ``Tf = 1/(filter_ratio wc)``. The derivative branch at ``wc`` is
  ``Kd wc (1/N + j)/(1 + 1/N^2)`` with ``N = filter_ratio``, so real and imaginary parts
  of ``C(j wc) = Z`` are two linear equations in ``Kp`` and ``Kd``:
  ``Kp = (Re Z - Im Z/N)/(1 + 1/(N r))``, ``Kd = (Im Z + Kp/r)(1 + 1/N^2)/wc``.
* **I only** when ``Z`` asks for more than 90 deg of lag (the plant's own phase is too
  small at ``wc``): ``C = Ki/s`` with ``Ki = wc |Z|`` keeps the crossover and gives more
  phase margin than asked. More than 90 deg of lead is out of a PID's reach: no design.

The margin handed to the tuner is a lower bound: like the commercial tool, which aims at
about 60 deg unless told otherwise, it designs for ``max(PM_min + PM_PAD, PM_FLOOR)``, and
for ``PM_min + PM_PAD`` only when that gives no design.
Without a crossover target (higher-order tasks) it scans a logarithmic grid of
crossovers and keeps the stable design meeting the margin that settles fastest.
"""

from __future__ import annotations

import cmath
import math
import zlib
from dataclasses import dataclass

import numpy as np

from controlagent.control.evaluator import closed_loop, measure
from controlagent.errors import ControlAgentError
from controlagent.control.loopshape import Controller
from controlagent.control.plant import Plant

#: The crossover is drawn as C / Ts with C uniform in this range (the paper's setup).
C_RANGE = (3.0, 5.0)
#: Degrees aimed above the required phase margin, so rounding cannot land just below it.
PM_PAD = 1.0
#: Phase margin the tuner aims at whenever the requirement is lower (deg).
PM_FLOOR = 60.0
INTEGRAL_RATIO = 3.0
FILTER_RATIO = 10.0


@dataclass(frozen=True)
class PIDGains:
    """``C(s) = Kp + Ki/s + Kd s / (Tf s + 1)``; ``Kd = Tf = 0`` is a PI (``Kp = 0``: I only)."""

    kp: float
    ki: float
    kd: float = 0.0
    tf: float = 0.0

    def controller(self) -> Controller:
        """The transfer function over one common denominator ``s (Tf s + 1)``."""
        if self.kd == 0.0 and self.tf == 0.0:
            return Controller.from_coeffs([self.kp, self.ki], [1.0, 0.0])
        num = [self.kp * self.tf + self.kd, self.kp + self.ki * self.tf, self.ki]
        return Controller.from_coeffs(num, [self.tf, 1.0, 0.0])

    @property
    def kind(self) -> str:
        return "PIDF" if self.tf else ("PI" if self.kp else "I")

    def to_dict(self) -> dict[str, float]:
        return {"Kp": self.kp, "Ki": self.ki, "Kd": self.kd, "Tf": self.tf}


@dataclass(frozen=True)
class TuneResult:
    """The tuned gains (None when no PID fits), the crossover used and a sentence on it."""

    gains: PIDGains | None
    wc: float | None
    note: str


def design_margins(pm_min: float) -> list[float]:
    """Phase margins to design for, in order: ``PM_FLOOR`` if above the requirement, then
    the requirement itself (each at least ``PM_PAD`` above ``pm_min``)."""
    return sorted({max(pm_min + PM_PAD, PM_FLOOR), pm_min + PM_PAD}, reverse=True)


def tune_at(plant: Plant, wc: float, pm: float, integral_ratio: float = INTEGRAL_RATIO,
            filter_ratio: float = FILTER_RATIO) -> PIDGains | None:
    """Gains putting the gain crossover at ``wc`` (rad/s) with phase margin ``pm`` (deg).

    None when the plant's phase at ``wc`` would need more than 90 deg of lead, or the
    plant response vanishes there.
    """
    g = complex(plant.response(wc))
    if not cmath.isfinite(g) or abs(g) == 0.0:
        return None
    z = cmath.rect(1.0, math.radians(pm - 180.0)) / g
    if z.real <= 0.0:
        return PIDGains(0.0, wc * abs(z)) if z.imag < 0.0 else None
    ki_pi = -wc * z.imag
    if ki_pi * integral_ratio >= z.real * wc:
        return PIDGains(z.real, ki_pi)
    n, r = filter_ratio, integral_ratio
    kp = (z.real - z.imag / n) / (1.0 + 1.0 / (n * r))
    kd = (z.imag + kp / r) * (1.0 + 1.0 / (n * n)) / wc
    if kp <= 0.0 or kd < 0.0:
        return PIDGains(z.real, ki_pi) if ki_pi > 0.0 else None
    return PIDGains(kp, kp * wc / r, kd, 1.0 / (n * wc))


def crossover_draw(seed: int, trial: int, task_type: str, task_id: int,
                   window: tuple[float, float]) -> tuple[float, float, float]:
    """``(wc, C, Ts)`` for one trial: ``C ~ U(3, 5)``, ``Ts ~ U(window)``, ``wc = C/Ts``.

    The stream depends only on the seed, the trial and the task, so a run draws the same
    numbers whatever the order of jobs or the number of workers.
    """
    rng = np.random.default_rng([seed, trial, zlib.crc32(task_type.encode()), task_id])
    c = float(rng.uniform(*C_RANGE))
    ts = 0.0
    while ts <= 0.0:
        ts = float(rng.uniform(*window))
    return c / ts, c, ts


def _stable(plant: Plant, controller: Controller) -> bool:
    """Closed-loop stability from the characteristic polynomial (cheap pre-check)."""
    _, char, _ = closed_loop(plant, controller)
    char = np.trim_zeros(char, "f")
    return char.size >= 2 and bool(np.all(np.roots(char).real < 0))


def _plant_scale(plant: Plant) -> float:
    """A frequency typical of the plant: the geometric mean of its pole and zero magnitudes."""
    mags = [abs(r) for r in np.concatenate([plant.poles, plant.zeros]) if abs(r) > 1e-9]
    return float(math.exp(np.mean(np.log(mags)))) if mags else 1.0


def tune_bandwidth(plant: Plant, pm_min: float, design_pm: float, points: int = 61,
                   decades: float = 3.0) -> TuneResult:
    """Without a crossover target: the grid crossover whose stable design settles fastest.

    Crossovers on a log grid around the plant's own frequencies are each tuned in closed
    form for ``design_pm``; among the designs that are stable and meet ``pm_min`` the one
    with the shortest settling time wins (fast crossovers with a slow integral tail lose).
    """
    best: tuple[float, float, PIDGains] | None = None
    for wc in _plant_scale(plant) * np.logspace(-decades, decades, points):
        gains = tune_at(plant, float(wc), design_pm)
        if gains is None:
            continue
        try:
            k = gains.controller()
            if not _stable(plant, k):
                continue
            perf = measure(plant, k)
        except (ControlAgentError, ValueError, ArithmeticError, np.linalg.LinAlgError):
            continue
        if perf.stable and perf.phase_margin >= pm_min and perf.settling_time is not None:
            if best is None or perf.settling_time < best[0]:
                best = (perf.settling_time, float(wc), gains)
    if best is None:
        return TuneResult(None, None, "no crossover on the grid gives a stable loop with the phase margin")
    ts, wc, gains = best
    return TuneResult(gains, wc, f"{gains.kind} at {wc:.4g} rad/s, the grid crossover that settles fastest "
                                 f"({ts:.4g} s) with the margin")


def tune(plant: Plant, pm_min: float, wc: float | None) -> TuneResult:
    """PID gains for a minimum phase margin, at crossover ``wc`` when one is given.

    Each of :func:`design_margins` is tried in turn; the first that yields a design wins.
    """
    for pm in design_margins(pm_min):
        if wc is None:
            result = tune_bandwidth(plant, pm_min, pm)
            if result.gains is not None:
                return result
            continue
        gains = tune_at(plant, wc, pm)
        if gains is not None:
            return TuneResult(gains, wc, f"{gains.kind} with crossover {wc:.4g} rad/s for {pm:g} deg")
    if wc is None:
        return TuneResult(None, None, "no crossover on the grid gives a stable loop with the phase margin")
    return TuneResult(None, wc, f"no PID gives {pm_min:g} deg of phase margin at {wc:.4g} rad/s")
