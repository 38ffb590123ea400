"""The closed loop's unit step response, and the figures read off it (one home for both).

Every caller (the evaluator, the plots, the notebook API) takes its step response from
:func:`step_response` and its settling time, overshoot and rise time from :func:`figures`.

* A **delay-free loop** (:mod:`controlagent.control.statespace`) is sampled with the matrix
  exponential of ``[[A, b], [0, 0]]``: the reference step is constant, so each sample is
  the exact response, with its exact first and second derivatives; between samples the
  quintic through both (exact to about ``(h |p|)^6 / 46080``, 3e-13 of a live mode)
  locates the band exit, the peak and the level crossings.
* A **delayed loop** is integrated by the method of steps (:mod:`controlagent.control.method_of_steps`).
* **The step follows the loop**: ``h |p| <= STEP_RADIANS`` for every closed-loop mode
  ``p`` still alive, so steps double as the fast modes die.
* **The run stops when the response is shown settled**: for a delay-free loop, a
  Lyapunov bound ``|y - y_ss| <= sqrt(c P^-1 c' (x - x_ss)' P (x - x_ss))`` proves that no
  later sample leaves the band (nor beats the peak already seen). A run that needs more
  than ``MAX_STEPS`` steps is not settled, and its figures are *unknown* with that reason,
  never "never settles".
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from controlagent.control import statespace
from controlagent.control.method_of_steps import delayed_step
from controlagent.control.rational import trim
from controlagent.control.statespace import FeedbackLoop, ModeScales, StateSpace, StepResponse, alive_speed, balance

#: The settling band, a fraction of the final value.
SETTLING_BAND = 0.02
#: Samples per block of a delay-free run (one matrix product yields them all).
_CHUNK = 256


@dataclass(frozen=True)
class Figures:
    """Settling time (s), overshoot (%) and 10-90% rise time (s); None with ``unknown`` set
    when the run could not show them."""

    settling_time: float | None
    overshoot: float | None
    rise_time: float | None
    unknown: str | None = None


def _rational(loop: FeedbackLoop, model: ModeScales, band: float, t_end: float | None, final: float) -> StepResponse:
    """Exact samples of a delay-free loop (see the module docstring)."""
    from scipy.linalg import expm

    a, b, c, d = loop.closed()
    a, b, c = balance(a, b, c)
    n = a.shape[0]
    if n == 0:
        return StepResponse(np.zeros(1), np.array([d]), final, True)
    big = np.zeros((n + 1, n + 1))
    big[:n, :n], big[:n, n] = a, b
    out = np.append(c, d)
    band_amp = band * abs(final) if final else band
    lives = model.lifetimes(1e-3 * band_amp)
    bound = None if t_end is not None else _lyapunov_bound(a, b, c)
    h0 = statespace.STEP_RADIANS / max(alive_speed(lives, 0.0), 1e-300)
    if t_end is not None:
        h0 = min(h0, t_end / 2000)
    z = np.zeros(n + 1)
    z[n] = 1.0
    t, level, cache = 0.0, 0, {}
    ts, ys, dys, d2ys = [], [], [], []
    peak = -math.inf
    sgn = 1.0 if final >= 0 else -1.0
    settled, reason = False, ""
    tail = _QuietTail(final, band)
    while True:
        speed = alive_speed(lives, t)
        want = statespace.STEP_RADIANS / speed if speed > 0 else h0 * 2.0 ** 60
        if t_end is not None:
            want = min(want, t_end / 2000)
        while h0 * 2.0 ** (level + 1) <= want and level < 200:
            level += 1
        if level not in cache:
            cache[level] = _chunk_maps(expm(big * (h0 * 2.0**level)), np.vstack([out, out @ big, out @ big @ big]))
        rows, jump = cache[level]
        h = h0 * 2.0**level
        y, dy, d2y = rows @ z
        ts.append(t + h * np.arange(_CHUNK))
        ys.append(y)
        tail.add(ts[-1], y)
        dys.append(dy)
        d2ys.append(d2y)
        peak = max(peak, float(np.max(sgn * y)))
        z = jump @ z
        t += _CHUNK * h
        count = len(ys) * _CHUNK
        if t_end is not None:
            if t >= t_end or count >= statespace.MAX_STEPS:
                break
            continue
        if bound is not None:
            rest = bound(z[:n])
            if rest < band_amp and rest <= max(peak - abs(final), 1e-3 * band_amp):
                settled = True
                break
        elif t >= max((life for life, _ in lives), default=0.0) and tail.quiet():
            settled = True
            break
        if count >= statespace.MAX_STEPS:
            reason = (f"the response had not settled after {statespace.MAX_STEPS} steps ({t:.4g} s); "
                      "its settling time could not be measured")
            break
    ts.append(np.array([t]))
    ys.append(np.array([out @ z]))
    dys.append(np.array([out @ big @ z]))
    d2ys.append(np.array([out @ big @ big @ z]))
    return StepResponse(np.concatenate(ts), np.concatenate(ys), final, settled, reason,
                        dy=np.concatenate(dys), d2y=np.concatenate(d2ys))


def _chunk_maps(phi: np.ndarray, out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For output rows ``out`` (y and its first two derivatives), ``out @ phi^j`` for ``j < _CHUNK`` stacked as
    ``(3, _CHUNK, n + 1)`` (so one product gives a block of samples), and ``phi^_CHUNK``."""
    rows, power = out[:, None, :], phi
    while rows.shape[1] < _CHUNK:
        rows = np.concatenate([rows, rows @ power], axis=1)
        power = power @ power
    return rows, power


def _lyapunov_bound(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> Callable[[np.ndarray], float] | None:
    """``x -> sup over later times of |y - y_ss|`` from a Lyapunov function (None if unusable).

    With ``A' P + P A = -I`` the quadratic ``e' P e`` of ``e = x - x_ss`` never grows, and
    ``|c e| <= sqrt(c P^-1 c') sqrt(e' P e)`` (Cauchy-Schwarz in the ``P`` inner product).
    """
    from scipy.linalg import cho_factor, cho_solve, solve_continuous_lyapunov

    try:
        p = solve_continuous_lyapunov(a.T, -np.eye(a.shape[0]))
        p = (p + p.T) / 2
        factor = cho_factor(p)
        gain = float(c @ cho_solve(factor, c))
        x_ss = -np.linalg.solve(a, b)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not (math.isfinite(gain) and gain >= 0 and np.all(np.isfinite(x_ss))):
        return None

    def bound(x: np.ndarray) -> float:
        e = x - x_ss
        return math.sqrt(gain * max(float(e @ p @ e), 0.0))

    return bound


class _QuietTail:
    """Whether the last quarter of a run so far stays within half the band around ``final``.

    Asked after every chunk of samples; it keeps each chunk's largest distance from
    ``final`` in a sliding-window maximum, so a question costs one chunk's work rather than
    the whole run's (a run of millions of samples took minutes when each question
    re-read every sample).
    """

    def __init__(self, final: float, band: float) -> None:
        self.final, self.limit = final, 0.5 * band * abs(final)
        self.times: list[np.ndarray] = []
        self.devs: list[np.ndarray] = []
        self.maxes: deque[tuple[int, float]] = deque()  # (chunk, its largest distance), decreasing
        self.first = 0  # the chunk holding the start of the last quarter

    def add(self, t: np.ndarray, y: np.ndarray) -> None:
        dev = np.abs(y - self.final)
        i, m = len(self.times), float(np.max(dev))
        self.times.append(t)
        self.devs.append(dev)
        while self.maxes and self.maxes[-1][1] <= m:
            self.maxes.pop()
        self.maxes.append((i, m))

    def quiet(self) -> bool:
        cut = 0.75 * float(self.times[-1][-1])
        while self.times[self.first][-1] < cut:
            self.first += 1
        while self.maxes and self.maxes[0][0] <= self.first:
            self.maxes.popleft()
        later = self.maxes[0][1] if self.maxes else -math.inf
        edge = float(np.max(self.devs[self.first][self.times[self.first] >= cut]))
        return max(later, edge) < self.limit


# --------------------------------------------------------------------------- entry points

def step_response(plant_num: Sequence[float], plant_den: Sequence[float], ctrl_num: Sequence[float],
                  ctrl_den: Sequence[float], delay: float = 0.0, *, band: float = SETTLING_BAND,
                  t_end: float | None = None) -> StepResponse:
    """Unit step response of the unity-feedback loop ``G e^{-s delay} K``.

    Without ``t_end`` the run goes on until the response is shown settled (the loop must
    be stable); with it, until ``t_end`` (for a plot, also of an unstable loop).

    Examples
    --------
    ``1/(s (s^2 + 3 s + 3))`` under unit feedback is ``1/(s + 1)^3``, a triple pole:

    >>> f = figures(step_response([1], [1, 3, 3, 0], [1], [1]))
    >>> round(f.settling_time, 4), round(f.overshoot, 6)
    (7.5166, 0.0)
    """
    from controlagent.control.rational import pade

    pn, pd, kn, kd = (trim(np.atleast_1d(np.asarray(p, float))) for p in (plant_num, plant_den, ctrl_num, ctrl_den))
    final = final_value(pn, pd, kn, kd)
    loop = FeedbackLoop.of(StateSpace.of(pn, pd), StateSpace.of(kn, kd))
    num, den = np.convolve(pn, kn), np.convolve(pd, kd)
    if delay > 0:
        dn, dd = pade(float(delay), 5)
        num, den = np.convolve(num, dn), np.convolve(den, dd)
    model = ModeScales.of(num, np.polyadd(den, num))
    if delay > 0:
        fast = max([0.0, *(abs(r) for p in (pd, kd) if p.size > 1 for r in np.roots(p))])
        return delayed_step(loop, float(delay), model, fast, band, t_end, final)
    return _rational(loop, model, band, t_end, final)


def dc_gain(num: Sequence[float], den: Sequence[float]) -> float:
    """``L(0)`` of ``num/den``: inf with more integrators than differentiators, 0 with fewer.

    >>> dc_gain([2, 4], [1, 2]), dc_gain([1], [1, 0]), dc_gain([1, 0], [1, 1])
    (2.0, inf, 0.0)
    """
    num, den = np.asarray(num, float), np.asarray(den, float)
    zn = num.size - 1 - int(np.flatnonzero(num)[-1]) if np.any(num) else math.inf
    zd = den.size - 1 - int(np.flatnonzero(den)[-1])
    if zd > zn:
        return math.inf
    if zn > zd:
        return 0.0
    return float(num[num.size - 1 - int(zn)] / den[den.size - 1 - zd])


def final_value(plant_num: Sequence[float], plant_den: Sequence[float], ctrl_num: Sequence[float],
                ctrl_den: Sequence[float]) -> float:
    """The closed loop's final value for a unit step: ``L(0)/(1 + L(0))``, 1 when ``L`` has more
    integrators than differentiators, 0 when fewer.

    >>> final_value([2], [1, 1], [1], [1]), final_value([1], [1, 0], [1], [1])
    (0.6666666666666666, 1.0)
    """
    pn, pd, kn, kd = (trim(np.atleast_1d(np.asarray(p, float))) for p in (plant_num, plant_den, ctrl_num, ctrl_den))
    l0 = dc_gain(np.convolve(pn, kn), np.convolve(pd, kd))
    if math.isinf(l0):
        return 1.0
    return l0 / (1.0 + l0) if l0 != -1.0 else math.inf


def figures(resp: StepResponse, band: float = SETTLING_BAND) -> Figures:
    """Settling time (last exit from the band), overshoot (%) and 10-90% rise time.

    Between samples the band exit, the peak and the level crossings are solved on the
    quintic through the samples' exact values and derivatives where the run has them, else
    interpolated (linearly; the peak by a parabola). Figures of a run that did not settle
    are unknown.
    """
    final, t, y = resp.final, resp.t, resp.y
    if final == 0 or not math.isfinite(final):
        return Figures(None, None, None, "the closed loop has zero DC gain: the output does not follow a step")
    if not resp.settled:
        return Figures(None, None, None, resp.reason or "the response did not settle within the run")
    band_amp = band * abs(final)
    err = np.abs(y - final) - band_amp
    outside = np.flatnonzero(err > 0)
    if outside.size == 0:
        ts = float(t[0])
    else:
        k = int(outside[-1])
        if k + 1 >= t.size:
            return Figures(None, None, None, "the response is outside the band at the end of the run")
        ts = _crossing(resp, k, lambda v: abs(v - final) - band_amp, err[k], err[k + 1])
    sgn = 1.0 if final > 0 else -1.0
    ys, level = sgn * y, abs(final)
    overshoot = max(0.0, (_peak(resp, ys, sgn) / level - 1.0) * 100.0)
    lo, hi = np.flatnonzero(ys >= 0.1 * level), np.flatnonzero(ys >= 0.9 * level)
    rise = None
    if lo.size and hi.size:
        def cross(i: int, frac: float) -> float:
            if i == 0:
                return float(t[0])
            return _crossing(resp, i - 1, lambda v: sgn * v - frac * level, ys[i - 1] - frac * level,
                             ys[i] - frac * level)
        rise = cross(int(hi[0]), 0.9) - cross(int(lo[0]), 0.1)
    return Figures(float(ts), float(overshoot), None if rise is None else float(rise))


def _hermite(resp: StepResponse, k: int) -> tuple[float, float, np.ndarray] | None:
    """``(t0, h, [a0 .. a5])``: the quintic in ``s = (t - t0)/h`` through samples ``k`` and
    ``k + 1`` with their exact first and second derivatives, exact to about
    ``(h |p|)^6 / 46080`` of a live mode (None without derivatives or across a jump)."""
    t0, t1 = float(resp.t[k]), float(resp.t[k + 1])
    if resp.dy is None or resp.d2y is None or t1 <= t0:
        return None
    h = t1 - t0
    y0, y1 = resp.y[k], resp.y[k + 1]
    m0, m1 = resp.dy[k] * h, resp.dy[k + 1] * h
    c0, c1 = resp.d2y[k] * h * h, resp.d2y[k + 1] * h * h
    r0, r1, r2 = y1 - y0 - m0 - c0 / 2, m1 - m0 - c0, c1 - c0
    return t0, h, np.array([y0, m0, c0 / 2, 10 * r0 - 4 * r1 + r2 / 2, -15 * r0 + 7 * r1 - r2,
                            6 * r0 - 3 * r1 + r2 / 2])


def _value(c: np.ndarray, x: float) -> float:
    acc = 0.0
    for coeff in c[::-1]:
        acc = acc * x + coeff
    return float(acc)


def _crossing(resp: StepResponse, k: int, f: Callable[[float], float], f0: float, f1: float) -> float:
    """Where ``f(y)`` changes sign between samples ``k`` and ``k + 1`` (on the polynomial through
    them where the run has derivatives, :func:`_hermite`)."""
    t0, t1 = float(resp.t[k]), float(resp.t[k + 1])
    if t1 <= t0:
        return t0
    quintic = _hermite(resp, k)
    if quintic is not None and f0 * f1 < 0:
        from scipy.optimize import brentq

        _, h, c = quintic
        s = brentq(lambda x: f(_value(c, x)), 0.0, 1.0, xtol=1e-15, rtol=1e-15)
        return t0 + s * h
    return t0 + f0 * (t1 - t0) / (f0 - f1) if f0 != f1 else t1


def _peak(resp: StepResponse, ys: np.ndarray, sgn: float) -> float:
    """The largest value of ``sgn * y``, refined between the samples around the largest one."""
    t = resp.t
    i = int(np.argmax(ys))
    peak = float(ys[i])
    if not 0 < i < ys.size - 1 or not t[i - 1] < t[i] < t[i + 1]:
        return peak
    if resp.dy is not None:
        for k in (i - 1, i):
            quintic = _hermite(resp, k)
            if quintic is None:
                continue
            c = quintic[2]
            slope = np.polyder(c[::-1])
            for s in np.roots(slope) if np.any(slope[:-1]) else []:
                if abs(s.imag) < 1e-9 and 0 < s.real < 1:
                    peak = max(peak, sgn * _value(c, float(s.real)))
        return peak
    return max(peak, _vertex(t[i - 1:i + 2], ys[i - 1:i + 2]))


def _vertex(t: np.ndarray, y: np.ndarray) -> float:
    """The top of the parabola through three points."""
    coeffs = np.polyfit(t - t[1], y, 2)
    if coeffs[0] >= 0:
        return float(y[1])
    return float(coeffs[2] - coeffs[1] ** 2 / (4 * coeffs[0]))
