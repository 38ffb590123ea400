"""Exact-delay step response of the unity-feedback loop ``G(s) e^{-s tau} K(s)``.

The closed loop is integrated by the method of steps. Time is cut into blocks of one
delay each; inside block ``j`` the plant input ``u(t - tau)`` is the controller output of
block ``j - 1``, already known, so the plant's output over the whole block follows, then
the error ``e = 1 - y`` and the controller output over the same block. No rational model
of the delay is involved.

Both blocks are written in modal form ``H(s) = d + sum r_i/(s - p_i)`` and every mode is
propagated exactly for an input that is linear between samples (a first-order hold), so
the only error is the linear interpolation of the smooth block inputs, second order in
the step ``h``. Jumps of the signals (the reference step at 0, a controller feedthrough,
and with a plant feedthrough their echoes every ``tau``) fall on block boundaries, where
both one-sided limits are kept, so they cost no accuracy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controlagent.rational import separate_poles, trim


#: Largest ``h * w`` for the fastest frequency the loop's signals carry.
STEP_RADIANS = 0.05
#: Fewest and most integration steps per delay.
MIN_STEPS_PER_DELAY, MAX_STEPS_PER_DELAY = 8, 1_000
#: Most delay intervals one simulation may take (bounds the evaluator's time).
MAX_BLOCKS = 20_000
#: Most samples one simulation may keep.
MAX_SAMPLES = 2_000_000


def _mode_weights(z: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``g0 = h (e^z - 1)/z`` and ``g1 = h (e^z - 1 - z)/z^2`` for ``z = p h``, exact at z = 0.

    For ``x' = p x + v`` with ``v`` linear from ``v0`` to ``v1`` over one step,
    ``x1 = e^z x0 + g0 v0 + g1 (v1 - v0)``.
    """
    small = np.abs(z) < 1e-3
    safe = np.where(small, 1.0, z)
    em1 = np.exp(safe) - 1.0
    g0 = np.where(small, 1 + z / 2 + z**2 / 6 + z**3 / 24, em1 / safe)
    g1 = np.where(small, 0.5 + z / 6 + z**2 / 24 + z**3 / 120, (em1 - safe) / safe**2)
    return h * g0, h * g1


@dataclass(frozen=True)
class HoldBlock:
    """A proper rational block ``num/den`` over one delay interval of ``m`` steps, as matrices.

    With ``v`` the ``m + 1`` input samples (``v[0]`` just after the interval starts,
    ``v[-1]`` just before it ends) and ``x`` the modal state at its start, the output
    samples are ``out @ v + free @ x`` and the state at its end ``decay * x + to_state @ v``.
    Every pole of a conjugate pair is kept, so the output is real up to rounding.
    """

    out: np.ndarray
    free: np.ndarray
    decay: np.ndarray
    to_state: np.ndarray

    @classmethod
    def build(cls, num: np.ndarray, den: np.ndarray, h: float, m: int) -> HoldBlock:
        """Partial fractions of ``num/den`` (repeated poles split by 1e-6), each mode exact
        for an input linear between samples, composed over ``m`` steps of ``h``."""
        d, poles, residues = _modes(num, den)
        g0, g1 = _mode_weights(poles * h, h)
        first, second, phi = g0 - g1, g1, np.exp(poles * h)
        n = np.arange(m + 1)
        powers = phi[:, None] ** n[None, :]
        kernel = np.empty((phi.size, m + 1), complex)
        kernel[:, 0] = second
        kernel[:, 1:] = first[:, None] * powers[:, :-1] + second[:, None] * powers[:, 1:]
        start = np.zeros((phi.size, m + 1), complex)
        start[:, 1:] = first[:, None] * powers[:, :-1]
        lag = n[:, None] - n[None, :]
        weights = residues @ kernel
        out = np.where(lag >= 0, weights[np.clip(lag, 0, m)], 0.0)
        out[:, 0] = residues @ start
        out[0, :] = 0.0
        out += d * np.eye(m + 1)
        to_state = kernel[:, ::-1].copy()
        to_state[:, 0] = start[:, m]
        return cls(out, (powers * residues[:, None]).T, powers[:, m], to_state)


def loop_map(g: HoldBlock, k: HoldBlock) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One delay interval of the closed loop as ``S' = M S + c``, with output ``y = Q S``.

    ``S`` holds the plant's and the controller's modal states at the interval's start and
    the controller output over the previous interval (the plant's input over this one).
    """
    ng, nk, nv = g.decay.size, k.decay.size, g.out.shape[0]
    zero = np.zeros
    q = np.hstack([g.free, zero((nv, nk)), g.out])
    m = np.vstack([np.hstack([np.diag(g.decay), zero((ng, nk)), g.to_state]),
                   np.hstack([-k.to_state @ q[:, :ng], np.diag(k.decay), -k.to_state @ g.out]),
                   np.hstack([-k.out @ g.free, k.free, -k.out @ g.out])])
    ones = np.ones(nv)
    c = np.concatenate([zero(ng), k.to_state @ ones, k.out @ ones])
    return m, c, q


def _modes(num: np.ndarray, den: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``num/den = d + sum r_i/(s - p_i)`` (poles and residues complex)."""

    num, den = trim(np.asarray(num, float)), trim(np.asarray(den, float))
    d = float(num[0] / den[0]) if num.size == den.size else 0.0
    rest = trim(np.polysub(num, d * den)) if d else num
    if den.size < 2:
        return d, np.zeros(0, complex), np.zeros(0, complex)
    poles = np.roots(den)
    split = separate_poles(poles)
    if split is not None:
        den, poles = np.real(np.poly(split)) * den[0], split
    return d, poles.astype(complex), np.polyval(rest, poles) / np.polyval(np.polyder(den), poles)


def step_size(delay: float, fastest: float) -> tuple[float, int]:
    """The step ``h = delay/m`` and ``m``, fine enough for frequencies up to ``fastest``."""
    m = math.ceil(delay * fastest / STEP_RADIANS) if math.isfinite(fastest) else MAX_STEPS_PER_DELAY
    m = int(min(MAX_STEPS_PER_DELAY, max(MIN_STEPS_PER_DELAY, m)))
    return delay / m, m


def simulate(plant_num: np.ndarray, plant_den: np.ndarray, ctrl_num: np.ndarray, ctrl_den: np.ndarray,
             delay: float, blocks: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit step response on ``blocks`` delay intervals of ``steps`` steps each.

    Returns times and outputs, ``steps + 1`` samples per block: each block boundary
    appears twice, with the value just before and just after it.
    """
    h = delay / steps
    g, k = HoldBlock.build(plant_num, plant_den, h, steps), HoldBlock.build(ctrl_num, ctrl_den, h, steps)
    m, c, q = loop_map(g, k)
    states = np.empty((blocks, c.size), complex)
    state = np.zeros(c.size, complex)
    for j in range(blocks):
        states[j] = state
        state = m @ state + c
    ys = np.real(states @ q.T)
    t = delay * (np.arange(blocks)[:, None] + np.arange(steps + 1)[None, :] / steps)
    return t.ravel(), ys.ravel()


def sampled_metrics(t: np.ndarray, y: np.ndarray, final: float, band: float) -> dict[str, float | None]:
    """Settling time, overshoot (%) and 10-90% rise time of a finely sampled step response.

    The last band exit and the level crossings are interpolated linearly and the peak
    parabolically between samples. The settling time is None when the response is
    still outside the band at the last sample.
    """

    band_amp = band * abs(final)
    err = np.abs(y - final) - band_amp
    outside = np.flatnonzero(err > 0)
    if outside.size == 0:
        ts: float | None = float(t[0])
    elif outside[-1] + 1 >= t.size:
        ts = None
    else:
        k = outside[-1]
        dt = t[k + 1] - t[k]
        ts = float(t[k] + err[k] * dt / (err[k] - err[k + 1])) if dt > 0 else float(t[k])
    ys = y if final > 0 else -y
    level = abs(final)
    return {"settling_time": ts, "overshoot": max(0.0, (_peak(t, ys) / level - 1.0) * 100.0),
            "rise_time": _rise(t, ys, level, cross_time)}


def _peak(t: np.ndarray, ys: np.ndarray) -> float:
    i = int(np.argmax(ys))
    peak = float(ys[i])
    if 0 < i < ys.size - 1 and t[i - 1] < t[i] < t[i + 1]:
        a, b, c = ys[i - 1], ys[i], ys[i + 1]
        curve = a - 2 * b + c
        if curve < 0:
            peak = max(peak, float(b - (c - a) ** 2 / (8 * curve)))
    return peak


def _rise(t: np.ndarray, ys: np.ndarray, level: float, cross) -> float | None:  # type: ignore[no-untyped-def]
    lo_idx = np.flatnonzero(ys >= 0.1 * level)
    hi_idx = np.flatnonzero(ys >= 0.9 * level)
    if not (lo_idx.size and hi_idx.size):
        return None
    return float(cross(t, ys, hi_idx[0], 0.9 * level) - cross(t, ys, lo_idx[0], 0.1 * level))


def settled(t: np.ndarray, y: np.ndarray, final: float, band: float) -> bool:
    """Whether the run was long enough: its last quarter stays within half the band and,
    when the response overshoots, holds no peak above the earlier ones."""
    tail = t >= 0.75 * t[-1]
    if not np.max(np.abs(y[tail] - final)) < 0.5 * band * abs(final):
        return False
    ys = y if final > 0 else -y
    return bool(np.max(ys[tail]) <= abs(final) or np.max(ys[tail]) < np.max(ys[~tail]))


def cross_time(t: np.ndarray, y: np.ndarray, i: int, level: float) -> float:
    """The time sample ``i`` of ``y`` crosses ``level``, by linear interpolation from sample ``i - 1``."""
    if i == 0:
        return float(t[0])
    t0, t1, y0, y1 = t[i - 1], t[i], y[i - 1], y[i]
    return float(t0 + (level - y0) * (t1 - t0) / (y1 - y0)) if y1 != y0 else float(t1)
