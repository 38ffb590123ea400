"""Plant and controller in state space, closed around unity feedback, and the time scales
of the closed loop's modes: what :mod:`controlagent.control.response` (delay-free loops) and
:mod:`controlagent.control.method_of_steps` (delayed loops) sample.

No partial-fraction or modal expansion is used for any value: repeated and clustered
poles cost nothing. The modes of a rational model of the loop (for a delay, its Padé-5
model) only set step sizes and the least length of a delayed run.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controlagent.control.rational import trim

#: Largest ``h |p|`` for a closed-loop mode ``p`` still alive.
STEP_RADIANS = 0.05
#: Most integration steps (and samples) one response may take: bounds time and memory.
MAX_STEPS = 2_000_000


@dataclass(frozen=True)
class StateSpace:
    """A single-input single-output block ``x' = A x + b u``, ``y = c x + d u``."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: float

    @classmethod
    def of(cls, num: Sequence[float], den: Sequence[float]) -> StateSpace:
        """A balanced realisation of the proper rational ``num/den``."""
        from scipy.signal import tf2ss

        num, den = trim(np.atleast_1d(np.asarray(num, float))), trim(np.atleast_1d(np.asarray(den, float)))
        if den.size == 1:
            return cls(np.zeros((0, 0)), np.zeros(0), np.zeros(0), float(num[-1] / den[0]) if num.size else 0.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy's note on a tiny leading numerator coefficient
            a, b, c, d = tf2ss(num, den)
        a, b, c = balance(a, b[:, 0], c[0])
        return cls(a, b, c, float(d[0, 0]))

    @property
    def order(self) -> int:
        return self.a.shape[0]


@dataclass(frozen=True)
class StepResponse:
    """Samples ``(t, y)`` of the closed loop's unit step response.

    ``t`` is non-decreasing; a jump of ``y`` appears as two samples at one time.
    ``settled`` says the run reached a time after which the response stays in the band
    (``reason`` says why not otherwise); ``dy`` and ``d2y`` hold the exact first and second
    derivatives at each sample of a delay-free run (None for a delayed one).
    """

    t: np.ndarray
    y: np.ndarray
    final: float
    settled: bool
    reason: str = ""
    dy: np.ndarray | None = None
    d2y: np.ndarray | None = None


# --------------------------------------------------------------------------- the loop

@dataclass(frozen=True)
class FeedbackLoop:
    """Plant and controller as one state ``X = [x_g, x_k]`` driven by the plant input ``w``.

    ``X' = A X + bw w + r`` (the unit reference enters through ``r``); the controller output
    is ``u = cu X + du w + d0`` and the plant output ``y = cy X + dy w``. Without a delay
    ``w = u`` and :meth:`closed` eliminates it.
    """

    a: np.ndarray
    bw: np.ndarray
    r: np.ndarray
    cu: np.ndarray
    du: float
    d0: float
    cy: np.ndarray
    dy: float

    @classmethod
    def of(cls, g: StateSpace, k: StateSpace) -> FeedbackLoop:
        ng, nk = g.order, k.order
        a = np.zeros((ng + nk, ng + nk))
        a[:ng, :ng] = g.a
        a[ng:, :ng] = -np.outer(k.b, g.c)
        a[ng:, ng:] = k.a
        bw = np.concatenate([g.b, -k.b * g.d])
        r = np.concatenate([np.zeros(ng), k.b])
        cu = np.concatenate([-k.d * g.c, k.c])
        cy = np.concatenate([g.c, np.zeros(nk)])
        return cls(a, bw, r, cu, -k.d * g.d, k.d, cy, g.d)

    def closed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The delay-free closed loop ``x' = A x + b``, ``y = c x + d`` (unit step input)."""
        q = 1.0 - self.du
        if q == 0:
            raise ValueError("ill-posed loop: 1 + L vanishes at infinite frequency")
        # u = (cu X + d0) / q
        a = self.a + np.outer(self.bw, self.cu) / q
        b = self.r + self.bw * self.d0 / q
        c = self.cy + self.dy * self.cu / q
        return a, b, c, self.dy * self.d0 / q


def balance(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The similar realisation ``(S^-1 A S, S^-1 b, c S)`` with ``S`` diagonal, rows and columns of ``A`` balanced."""
    if a.size == 0:
        return a, b, c
    from scipy.linalg import matrix_balance

    _, (scale, _) = matrix_balance(a, permute=False, separate=True)
    return a * scale[None, :] / scale[:, None], b / scale, c * scale


@dataclass(frozen=True)
class ModeScales:
    """A rational closed loop ``num/den`` (a delay's Padé-5 model): its modes' time scales.

    Only step sizes and, for a delayed loop, the least run length come from it; every
    sample comes from the exact loop.
    """

    poles: np.ndarray
    amplitudes: np.ndarray

    @classmethod
    def of(cls, num: np.ndarray, den: np.ndarray) -> ModeScales:
        den = trim(np.atleast_1d(np.asarray(den, float)))
        if den.size < 2:
            return cls(np.zeros(0, complex), np.zeros(0))
        poles = np.roots(den)
        with np.errstate(all="ignore"):
            res = np.polyval(num, poles) / (poles * np.polyval(np.polyder(den), poles))
        amp = np.where(np.isfinite(res), np.abs(res), np.inf)
        return cls(poles, np.minimum(amp, 1e12))

    def _decay(self, keep: np.ndarray | None) -> list[tuple[float, float, int, float]]:
        """(sigma, |p|, multiplicity, amplitude) of each stable mode kept."""
        out = []
        for i, p in enumerate(self.poles):
            if -p.real > 0 and (keep is None or keep[i]):
                mult = int(np.sum(np.abs(self.poles - p) <= 1e-2 * max(abs(p), 1e-300)))
                out.append((-p.real, abs(p), mult, float(self.amplitudes[i])))
        return out

    def lifetimes(self, level: float, keep: np.ndarray | None = None) -> list[tuple[float, float]]:
        """(time until a mode's share has decayed below ``level``, its speed |p|) per stable
        mode; repeated poles (within 1%) live longer by the ``t^k`` of their multiplicity."""
        return [((math.log(max(amp / level, 1.0)) + 3.0 * (mult - 1)) / sigma, speed)
                for sigma, speed, mult, amp in self._decay(keep)]

    def quiet_after(self, level: float) -> float:
        """The first time the modes' shares, summed, stay below ``level`` (``t^k`` included)."""
        modes = self._decay(None)
        if not modes:
            return 0.0

        def rest(t: float) -> float:
            return sum(amp * math.exp(-sigma * t) * max(1.0, (sigma * t) ** (mult - 1))
                       for sigma, _, mult, amp in modes)

        lo, hi = 0.0, max(lt for lt, _ in self.lifetimes(level / len(modes)))
        if rest(lo) <= level:
            return 0.0
        for _ in range(60):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if rest(mid) > level else (lo, mid)
        return hi


def alive_speed(lives: list[tuple[float, float]], t: float) -> float:
    """The fastest |p| among the modes still alive at ``t`` (else the slowest mode's)."""
    alive = [w for life, w in lives if life > t]
    if alive:
        return max(alive)
    return min((w for _, w in lives), default=0.0)
