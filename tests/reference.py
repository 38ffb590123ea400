"""Independent references for the evaluator's figures (they share no code with it).

* :func:`rk4_step` integrates the delayed (or delay-free) loop with a fixed-step classic
  Runge-Kutta method on unbalanced companion realisations, the delayed controller output
  kept in a buffer at half-step resolution (midpoints from a cubic Hermite of the state);
  steps divide the delay, so the jumps at its multiples fall on step boundaries.
* :func:`expm_step` samples a delay-free closed loop exactly on a uniform grid with one
  matrix exponential of its companion realisation (built from the closed-loop polynomial).
* :func:`grid_figures` reads settling time, overshoot and rise time off uniform samples
  (last band exit and crossings by linear interpolation, the peak as the largest sample).
* :func:`grid_phase_margin` finds every gain crossover of the exact ``L(jw)`` by sign
  changes of ``log |L|`` on a very dense log grid, and returns the margin of smallest size.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm
from scipy.signal import tf2ss


def _ss(num: list[float], den: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    a, b, c, d = tf2ss(num, den)
    return a, b[:, 0], c[0], float(d[0, 0])


def rk4_step(plant_num, plant_den, ctrl_num, ctrl_den, delay: float, t_end: float,
             h_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit step response of ``G e^{-s delay} K`` on ``[0, t_end]`` by fixed-step RK4."""
    if delay > 0:
        per = max(1, math.ceil(delay / h_max))
        h = delay / per
    else:
        per, h = 0, h_max
    steps = math.ceil(t_end / h)
    ys = rk4_batch([(plant_num, plant_den, ctrl_num, ctrl_den)], [h], per, steps)[0]
    return np.arange(steps + 1) * h, ys


def rk4_batch(loops, hs, per: int, steps: int) -> np.ndarray:
    """Step responses of many loops at once, each with its own step ``h`` and a delay of
    exactly ``per`` steps (0: no delay); all loops' plants and controllers share orders.

    Returns ``(len(loops), steps + 1)`` samples, loop ``i`` at times ``k hs[i]``.
    """
    parts = [(_ss(list(pn), list(pd)), _ss(list(kn), list(kd))) for pn, pd, kn, kd in loops]
    h = np.asarray(hs, float)
    ag = np.stack([g[0] for g, _ in parts]) * h[:, None, None]
    bg = np.stack([g[1] for g, _ in parts]) * h[:, None]
    cg, dg = np.stack([g[2] for g, _ in parts]), np.array([g[3] for g, _ in parts])
    ak = np.stack([k[0] for _, k in parts]) * h[:, None, None]
    bk = np.stack([k[1] for _, k in parts]) * h[:, None]
    ck, dk = np.stack([k[2] for _, k in parts]), np.array([k[3] for _, k in parts])
    n_loops, ng = bg.shape
    nk = bk.shape[1]

    def deriv(xg, xk, w):
        """Time-scaled state derivatives, controller and plant outputs for plant input ``w``."""
        y = np.einsum("bi,bi->b", cg, xg) + dg * w
        e = 1.0 - y
        u = np.einsum("bi,bi->b", ck, xk) + dk * e
        return (np.einsum("bij,bj->bi", ag, xg) + bg * w[:, None],
                np.einsum("bij,bj->bi", ak, xk) + bk * e[:, None], u, y)

    def closed(xg, xk):
        """Without a delay ``w = u``: the algebraic loop solved for the controller output."""
        u = (np.einsum("bi,bi->b", ck, xk) + dk * (1.0 - np.einsum("bi,bi->b", cg, xg))) / (1.0 + dk * dg)
        return deriv(xg, xk, u)

    xg, xk = np.zeros((n_loops, ng)), np.zeros((n_loops, nk))
    ys = np.empty((n_loops, steps + 1))
    if per == 0:
        for i in range(steps + 1):
            ys[:, i] = closed(xg, xk)[3]
            if i == steps:
                break
            k1 = closed(xg, xk)
            k2 = closed(xg + k1[0] / 2, xk + k1[1] / 2)
            k3 = closed(xg + k2[0] / 2, xk + k2[1] / 2)
            k4 = closed(xg + k3[0], xk + k3[1])
            xg = xg + (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]) / 6
            xk = xk + (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]) / 6
        return ys
    right = np.zeros((2 * steps + 3, n_loops))  # u just after each half step
    left = np.zeros_like(right)  # u just before (differs at jumps)

    def w_at(k2: int, before: bool) -> np.ndarray:
        j = k2 - 2 * per
        if j < 0:
            return np.zeros(n_loops)
        return left[j] if before else right[j]

    for i in range(steps + 1):
        w0 = w_at(2 * i, False)
        f0g, f0k, u0, y0 = deriv(xg, xk, w0)
        right[2 * i], ys[:, i] = u0, y0
        if i == steps:
            break
        wm, w1 = w_at(2 * i + 1, False), w_at(2 * i + 2, True)
        k2 = deriv(xg + f0g / 2, xk + f0k / 2, wm)
        k3 = deriv(xg + k2[0] / 2, xk + k2[1] / 2, wm)
        k4 = deriv(xg + k3[0], xk + k3[1], w1)
        ng_new = xg + (f0g + 2 * k2[0] + 2 * k3[0] + k4[0]) / 6
        nk_new = xk + (f0k + 2 * k2[1] + 2 * k3[1] + k4[1]) / 6
        f1g, f1k, u1, _ = deriv(ng_new, nk_new, w1)
        mid_g = (xg + ng_new) / 2 + (f0g - f1g) / 8  # cubic Hermite (time-scaled derivatives)
        mid_k = (xk + nk_new) / 2 + (f0k - f1k) / 8
        right[2 * i + 1] = left[2 * i + 1] = deriv(mid_g, mid_k, wm)[2]
        left[2 * i + 2] = u1
        xg, xk = ng_new, nk_new
    return ys


def expm_step(num: np.ndarray, den: np.ndarray, t_end: float, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact samples of the unit step response of ``num/den`` on a uniform grid."""
    a, b, c, d = _ss(list(num), list(den))
    n = a.shape[0]
    big = np.zeros((n + 1, n + 1))
    big[:n, :n], big[:n, n] = a, b
    t = np.linspace(0.0, t_end, samples)
    phi = expm(big * (t[1] - t[0]))
    block = 512
    powers = np.empty((block, n + 1, n + 1))  # phi^j, j < block
    powers[0] = np.eye(n + 1)
    for j in range(1, block):
        powers[j] = powers[j - 1] @ phi
    jump = powers[-1] @ phi
    z = np.zeros(n + 1)
    z[n] = 1.0
    out = np.append(c, d)
    ys = np.empty(samples)
    for start in range(0, samples, block):
        count = min(block, samples - start)
        ys[start:start + count] = (powers[:count] @ z) @ out
        z = jump @ z
    return t, ys


def grid_figures(t: np.ndarray, y: np.ndarray, final: float, band: float = 0.02) -> dict[str, float | None]:
    """Settling time, overshoot (%) and rise time of uniform samples (None: not settled)."""
    err = np.abs(y - final) - band * abs(final)
    out = np.flatnonzero(err > 0)
    if out.size and out[-1] == y.size - 1:
        ts = None
    elif out.size == 0:
        ts = 0.0
    else:
        k = out[-1]
        ts = float(t[k] + err[k] * (t[k + 1] - t[k]) / (err[k] - err[k + 1]))
    ys = y * math.copysign(1.0, final)
    level = abs(final)
    overshoot = max(0.0, (float(np.max(ys)) / level - 1) * 100)

    def cross(frac: float) -> float:
        i = int(np.flatnonzero(ys >= frac * level)[0])
        if i == 0:
            return float(t[0])
        return float(t[i - 1] + (frac * level - ys[i - 1]) * (t[i] - t[i - 1]) / (ys[i] - ys[i - 1]))

    rise = cross(0.9) - cross(0.1) if np.any(ys >= 0.9 * level) else None
    return {"settling_time": ts, "overshoot": overshoot, "rise_time": rise}


def grid_phase_margin(num, den, delay: float, lo: float, hi: float, points: int = 400_000) -> float:
    """The phase margin of smallest size over every gain crossover found on a dense grid."""
    w = np.geomspace(lo, hi, points)
    jw = 1j * w
    resp = np.polyval(num, jw) / np.polyval(den, jw) * np.exp(-jw * delay)
    mag = np.log(np.abs(resp))
    idx = np.flatnonzero(np.sign(mag[:-1]) * np.sign(mag[1:]) < 0)
    pms = []
    for i in idx:
        a, b = w[i], w[i + 1]
        for _ in range(60):
            m = math.sqrt(a * b)
            v = math.log(abs(np.polyval(num, 1j * m) / np.polyval(den, 1j * m)))
            if (v > 0) == (mag[i] > 0):
                a = m
            else:
                b = m
        wc = math.sqrt(a * b)
        ph = math.degrees(np.angle(np.polyval(num, 1j * wc) / np.polyval(den, 1j * wc) * np.exp(-1j * wc * delay)))
        pms.append((ph % 360.0) - 180.0)
    return min(pms, key=abs) if pms else math.inf
