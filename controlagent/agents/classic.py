"""Classic PI/PID rules from a plant model: SIMC's half rule and settings, in the loop-shaping family.

The plant is cut down to a first- or second-order model with an effective delay by the
half rule (:func:`reduce`); Skogestad's SIMC rules then give ``Kc``, ``tau_I`` and
``tau_D`` of a series PI/PID from one closed-loop time constant ``tau_c`` (:func:`rules`),
by default the effective delay (:func:`base_tau_c`), and :func:`knobs` writes that
controller in the family's knobs. One implementation serves the benchmark's SIMC tuner
(:mod:`controleval.simc`) and the expert's seeds when its own search stalls
(:mod:`controlagent.agents.family_search`). Pure rules: nothing here is measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controlagent.agents.specs import AGENTS
from controlagent.control.plant import Plant
from controlagent.errors import ControlAgentError

#: Multiples of the effective delay tried as ``tau_c``, in order, until the margin is met.
DETUNE: tuple[float, ...] = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 16.0, 20.0, 25.0, 32.0)
#: Where the reduced delay is zero, ``tau_c`` is this share of the model's time scale.
NO_DELAY_SHARE = 0.1
#: Bounds of the shape knobs in the family (:mod:`controlagent.agents.specs`).
BETA_MAX = 100.0


class SimcError(ControlAgentError):
    """A plant outside SIMC's rules (an unstable pole, a left-half-plane zero, >2 integrators)."""


@dataclass(frozen=True)
class Model:
    """The reduced plant ``k e^{-theta s} / (s^n (tau1 s + 1)(tau2 s + 1))``.

    ``integrators`` is ``n`` (0, 1 or 2); ``tau1`` is 0 when ``n`` > 0 (the integrator
    stands for an infinitely slow lag); ``tau2`` is 0 for the PI model.
    """

    gain: float
    integrators: int
    tau1: float
    tau2: float
    theta: float


@dataclass(frozen=True)
class Tuning:
    """A series PI/PID ``Kc (tau_I s + 1)(tau_D s + 1) / (tau_I s)`` (``tau_D = 0``: a PI)."""

    kc: float
    tau_i: float
    tau_d: float
    tau_c: float
    model: Model

    @property
    def kind(self) -> str:
        return "PID" if self.tau_d > 0 else "PI"

    def response(self, w: np.ndarray) -> np.ndarray:
        """``K(j w)`` of the ideal series controller."""
        s = 1j * np.asarray(w, dtype=float)
        return self.kc * (self.tau_i * s + 1) * (self.tau_d * s + 1) / (self.tau_i * s)


def _parts(plant: Plant) -> tuple[int, list[float], float]:
    """(integrators, lag time constants, delay added by right-half-plane zeros)."""
    poles, lags, integrators = plant.poles, [], 0
    for p in poles:
        if abs(p) < 1e-9:
            integrators += 1
        elif p.real > 0:
            raise SimcError(f"SIMC has no rule for the unstable pole {p:.4g}")
        elif p.imag >= 0:  # a complex pair counts as two lags of 1/|p| (its corner), once
            lags.extend([1.0 / abs(p)] * (1 if p.imag == 0 else 2))
    if integrators > 2:
        raise SimcError(f"SIMC has no rule for {integrators} integrators")
    extra = 0.0
    for z in plant.zeros:
        if z.real <= 0:
            raise SimcError(f"SIMC has no rule for the left-half-plane zero {z:.4g}")
        if z.imag != 0:
            raise SimcError(f"SIMC has no rule for the complex zero {z:.4g}")
        extra += 1.0 / z.real  # inverse response: counted as delay
    return integrators, sorted(lags, reverse=True), extra


def reduce(plant: Plant, pid: bool) -> Model:
    """The half rule: keep one (PI) or two (PID) lags, push the rest into the delay.

    The largest lag left out is split: half of it lengthens the smallest lag kept, half
    joins the delay; every smaller lag joins the delay whole. An integrator is a lag too
    slow to matter, so it takes the place of the first lag kept.
    """
    n, lags, extra = _parts(plant)
    lags = lags + [0.0, 0.0, 0.0]
    num = [c for c in plant.num if c != 0]
    den = list(plant.den)
    gain = float(num[-1] / den[len(den) - 1 - n])
    theta = plant.delay + extra
    kept = max(0, (2 if pid or n == 2 else 1) - n)  # lags kept besides the integrators
    taus = lags[:kept]
    if kept:
        taus[-1] += lags[kept] / 2
    theta += lags[kept] / 2 + sum(lags[kept + 1:])
    tau1 = taus[0] if n == 0 else 0.0
    tau2 = taus[-1] if pid and n < 2 else 0.0  # the second lag of a PID model (the first after an integrator)
    return Model(gain, n, tau1, tau2, theta)


def rules(model: Model, tau_c: float) -> Tuning:
    """SIMC's settings for a reduced model and a closed-loop time constant ``tau_c``."""
    k, th = model.gain, model.theta
    if model.integrators == 2:
        t = 4.0 * (tau_c + th)
        return Tuning(1.0 / (k * 4.0 * (tau_c + th) ** 2), t, t, tau_c, model)
    if model.integrators == 1:
        return Tuning(1.0 / (k * (tau_c + th)), 4.0 * (tau_c + th), model.tau2, tau_c, model)
    return Tuning(model.tau1 / (k * (tau_c + th)), min(model.tau1, 4.0 * (tau_c + th)), model.tau2, tau_c, model)


def choose(plant: Plant) -> Model:
    """SIMC's own pick: PID where the second lag outlasts the effective delay, else PI.

    A double integrator always needs the derivative.
    """
    pid = reduce(plant, pid=True)
    if pid.integrators == 2 or (pid.tau2 > pid.theta > 0):
        return pid
    return reduce(plant, pid=False)


def candidates(plant: Plant) -> list[Model]:
    """The models :func:`design` tries: SIMC's pick first, then the other structure."""
    first = choose(plant)
    if first.integrators == 2:
        return [first]
    other = reduce(plant, pid=first.tau2 == 0)
    return [first] if other == first or (first.tau2 == 0 and other.tau2 == 0) else [first, other]


def base_tau_c(model: Model) -> float:
    """``tau_c = theta``, or a share of the model's time scale when the delay is zero."""
    if model.theta > 0:
        return model.theta
    scale = model.tau1 or model.tau2 or 1.0 / max(abs(model.gain), 1e-12)
    return NO_DELAY_SHARE * scale


def crossover(plant: Plant, tuning: Tuning) -> float:
    """The highest frequency where the SIMC loop's gain falls through 1 (rad/s)."""
    centre = 1.0 / max(tuning.tau_c + tuning.model.theta, 1e-9)
    w = centre * np.logspace(-4, 4, 1601)
    mag = np.abs(np.asarray([plant.response(x) for x in w]) * tuning.response(w))
    above = np.nonzero(mag >= 1.0)[0]
    if above.size == 0 or above[-1] == w.size - 1:
        raise SimcError("the SIMC loop has no gain crossover in eight decades around 1/(tau_c + theta)")
    lo, hi = math.log(w[above[-1]]), math.log(w[above[-1] + 1])
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        val = abs(complex(plant.response(math.exp(mid))) * complex(tuning.response(np.array([math.exp(mid)]))[0]))
        lo, hi = (mid, hi) if val >= 1.0 else (lo, mid)
    return math.exp(0.5 * (lo + hi))


def knobs(plant: Plant, tuning: Tuning, lead: bool | None = None) -> tuple[float, ...]:
    """The family's knobs for a SIMC controller: ``omega_L`` at its crossover, zeros kept.

    ``beta_b = omega_L tau_I`` and ``beta_l = omega_L tau_D`` (clamped to [1, 100]; 1,
    no lead, for a PI); an agent without a lead knob (``lead`` False, by default the
    plant's own agent's structure) gets the PI part only.
    """
    wc = crossover(plant, tuning)
    six = [float(f"{wc:.6g}"), float(f"{min(wc * tuning.tau_i, BETA_MAX):.6g}")]
    if AGENTS[plant.agent].lead if lead is None else lead:
        six.append(float(f"{min(max(wc * tuning.tau_d, 1.0), BETA_MAX):.6g}"))
    return tuple(six)
