"""The exact-delay step response of ``G(s) e^{-s tau} K(s)`` by the method of steps.

Plant and controller are one state (:class:`controlagent.control.statespace.FeedbackLoop`) driven
by the delayed controller output ``w(t) = u(t - tau)``. Only ``w`` is interpolated (linear
between samples, a first-order hold; the rest is propagated with matrix exponentials).
Steps up to one delay read ``w`` from the stored history, one delay interval at a time
(:class:`Block`, one matrix product an interval); once the loop is smooth on the scale of
the delay, longer steps solve one scalar equation for the part of ``w`` that falls inside
the step. Jumps (the reference step, a controller feedthrough and its echoes) fall on step
boundaries, both one-sided values kept. See ``docs/evaluator.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controlagent.control import statespace
from controlagent.control.statespace import FeedbackLoop, ModeScales, StepResponse, alive_speed

#: Fewest and most steps per delay at the start of a delayed run.
MIN_STEPS_PER_DELAY, MAX_STEPS_PER_DELAY = 8, 1024


def _hold_maps(loop: FeedbackLoop, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``X1 = phi X0 + g0 w0 + gr + g1 (w1 - w0)`` for a plant input linear over a step ``h``."""
    from scipy.linalg import expm

    n = loop.a.shape[0]
    f = np.zeros((n + 3, n + 3))
    f[:n, :n], f[:n, n], f[:n, n + 1], f[n, n + 2] = loop.a, loop.bw, loop.r, 1.0 / h
    e = expm(f * h)
    return e[:n, :n], e[:n, n], e[:n, n + 1], e[:n, n + 2]


@dataclass(frozen=True)
class Block:
    """One delay interval of ``m`` equal steps as matrices, its plant input known.

    With ``wr`` the plant input at the ``m + 1`` samples (``wr[0]`` just after the start)
    and ``wl`` the same with ``wl[-1]`` just before the end, the controller and plant
    outputs are ``u = ou X0 + tu (wr, wl) + ...`` and the end state ``phi_m X0 + ...``.
    """

    ou: np.ndarray
    oy: np.ndarray
    tu_r: np.ndarray
    tu_l: np.ndarray
    ty_r: np.ndarray
    ty_l: np.ndarray
    cu0: np.ndarray
    cy0: np.ndarray
    phi_m: np.ndarray
    gx_r: np.ndarray
    gx_l: np.ndarray
    gx0: np.ndarray

    @classmethod
    def build(cls, loop: FeedbackLoop, h: float, m: int) -> Block:
        phi, g0, gr, g1 = _hold_maps(loop, h)
        ga = g0 - g1
        n = phi.shape[0]
        pw = np.empty((m + 1, n, n))
        pw[0] = np.eye(n)
        for i in range(m):
            pw[i + 1] = phi @ pw[i]
        ou, oy = pw.transpose(0, 2, 1) @ loop.cu, pw.transpose(0, 2, 1) @ loop.cy
        va, vb, vc = pw[:m] @ ga, pw[:m] @ g1, pw[:m] @ gr  # phi^k g, k < m
        # step l (0 <= l < m) adds phi^(i-1-l) (ga wr_l + g1 wl_{l+1} + gr) to X_i for i > l
        tu_r, ty_r = _lower(va @ loop.cu, 1, m), _lower(va @ loop.cy, 1, m)
        tu_l, ty_l = _lower(vb @ loop.cu, 0, m), _lower(vb @ loop.cy, 0, m)
        cum = np.concatenate([[0.0], np.cumsum(vc @ loop.cu)]) + loop.d0
        cumy = np.concatenate([[0.0], np.cumsum(vc @ loop.cy)])
        return cls(ou, oy, tu_r, tu_l, ty_r, ty_l, cum, cumy, pw[m], va[::-1].T, vb[::-1].T, vc.sum(axis=0))

    def run(self, x0: np.ndarray, wr: np.ndarray, wl: np.ndarray, loop: FeedbackLoop) -> tuple[np.ndarray, ...]:
        """Controller output (both ends' limits), plant output and the end state."""
        u = self.ou @ x0 + self.tu_r @ wr + self.tu_l @ wl + self.cu0
        y = self.oy @ x0 + self.ty_r @ wr + self.ty_l @ wl + self.cy0
        u_in, y_in = u + loop.du * wl, y + loop.dy * wl  # left limits (interior: both)
        u_start = u[0] + loop.du * wr[0]
        y_start = y[0] + loop.dy * wr[0]
        x_end = self.phi_m @ x0 + self.gx_r @ wr[:-1] + self.gx_l @ wl[1:] + self.gx0
        return u_start, u_in, y_start, y_in, x_end


def _lower(kernel: np.ndarray, lag: int, m: int) -> np.ndarray:
    """The ``(m + 1)``-square lower Toeplitz matrix ``T[i, j] = kernel[i - j - lag]`` (zero
    off the kernel); with ``lag = 0`` its first column is zero (``wl[0]`` drives no step)."""
    from scipy.linalg import toeplitz

    col = np.zeros(m + 1)
    col[lag:lag + m] = kernel[:m + 1 - lag] if lag else kernel
    t = toeplitz(col, np.zeros(m + 1))
    if lag == 0:
        t[:, 0] = 0.0
    return t


def delayed_step(loop: FeedbackLoop, delay: float, model: ModeScales, fast: float, band: float,
             t_end: float | None, final: float) -> StepResponse:
    """Method of steps on the joint state (see the module docstring)."""
    band_amp = band * abs(final) if final else band
    lives = model.lifetimes(1e-3 * band_amp, keep=np.abs(model.poles) * delay <= 4.0)  # its trustworthy modes
    last_life = model.quiet_after(0.25 * band_amp)
    speed0 = max(fast, alive_speed(lives, 0.0))
    per_delay = MIN_STEPS_PER_DELAY
    cap = t_end / 2000 if t_end is not None else math.inf
    while per_delay < MAX_STEPS_PER_DELAY and (delay * speed0 / per_delay > statespace.STEP_RADIANS
                                              or delay / per_delay > cap):
        per_delay *= 2
    tick = delay / per_delay
    # Jumps echo every delay while |du|^j matters (a biproper plant and controller).
    echoes = 0 if loop.du == 0 else max(0, math.ceil(math.log(1e-12) / math.log(min(abs(loop.du), 0.999))))
    # Fine steps while the step and its echoes and kinks cross the loop (they re-excite the
    # blocks' own fast modes every delay), then as the closed loop's modes allow.
    smooth_after = (max(echoes, 3) + 1) * per_delay
    x = np.zeros(loop.a.shape[0])
    prev_t, prev_u = np.array([-per_delay, 0]), np.zeros(2)  # u over the last interval (ticks)
    now, steps, blocks, implicit = 0, 1, {}, {}
    ts, ys = [np.zeros(1)], [np.zeros(1)]
    count, last_out, settled, reason = 1, 0.0, False, ""
    while True:
        t = now * tick
        speed = alive_speed(lives, t)
        want = min(statespace.STEP_RADIANS / speed if speed > 0 else math.inf, cap)
        while now >= smooth_after and steps * 2 * tick <= want and now % (steps * 2) == 0:
            steps *= 2
        if steps <= per_delay:  # one delay interval, its plant input known
            m = per_delay // steps
            if m not in blocks:
                blocks[m] = Block.build(loop, steps * tick, m)
            grid = np.arange(m + 1) * steps
            wr = np.interp(grid - per_delay + now, prev_t, prev_u)
            wl = wr.copy()
            wr[0], wl[-1] = prev_u[0], prev_u[-1]
            u_start, u_in, y_start, y_in, x = blocks[m].run(x, wr, wl, loop)
            sample_t = (now + grid) * tick
            u_samples = u_in.copy()
            u_samples[0] = u_start
            prev_t, prev_u = now + grid, u_samples
            y_block = y_in.copy()
            y_block[0] = y_start
            if loop.dy and y_start != ys[-1][-1]:
                ts.append(sample_t[:1])
                ys.append(np.array([y_start]))
            ts.append(sample_t[1:])
            ys.append(y_block[1:])
            now += per_delay
            count += m
            outside = np.flatnonzero(np.abs(y_block - final) >= 0.5 * band_amp)
            if outside.size:
                last_out = float(sample_t[outside[-1]])
        else:  # a step longer than the delay: the input's newest part is solved for
            if steps not in implicit:
                implicit[steps] = _hold_maps(loop, steps * tick)
            phi, g0, gr, g1 = implicit[steps]
            theta = 1.0 - per_delay / steps
            u_now = float(prev_u[-1])
            w0 = float(np.interp(now - per_delay, prev_t, prev_u))
            base = phi @ x + (g0 - g1) * w0 + gr
            beta = float(loop.cu @ g1) + loop.du
            u_end = (float(loop.cu @ base) + loop.d0 + beta * (1 - theta) * u_now) / (1 - beta * theta)
            w1 = (1 - theta) * u_now + theta * u_end
            x = base + g1 * w1
            y_end = float(loop.cy @ x) + loop.dy * w1
            prev_t, prev_u = np.array([now, now + steps]), np.array([u_now, u_end])
            now += steps
            count += 1
            ts.append(np.array([now * tick]))
            ys.append(np.array([y_end]))
            if abs(y_end - final) >= 0.5 * band_amp:
                last_out = now * tick
        t = now * tick
        if not np.all(np.isfinite(ys[-1])):
            reason = "the delayed simulation overflowed"
            break
        if t_end is not None:
            if t >= t_end or count >= statespace.MAX_STEPS:
                break
            continue
        if t >= last_life and t >= 8 * delay and last_out <= 0.75 * t:
            settled = True
            break
        if count >= statespace.MAX_STEPS:
            reason = (f"the exact delayed response had not settled after {statespace.MAX_STEPS} steps ({t:.4g} s, "
                      f"{t / delay:.4g} delays); its settling time could not be measured")
            break
    return StepResponse(np.concatenate(ts), np.concatenate(ys), final, settled, reason)
