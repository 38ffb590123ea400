"""Time figures of delayed loops against an independent exact-delay integration.

The reference integrates ``x_g' = A_g x_g + B_g u(t - tau)``, ``x_k' = A_k x_k + B_k e``
one delay at a time (the method of steps) with scipy's adaptive DOP853 and its dense
output for the delayed input; it shares no code with :mod:`controlagent.delayed`.

Tolerance (also stated in docs/evaluator.md): the overshoot agrees within
``OVERSHOOT_TOL`` percentage points; the settling time lies between the reference's
settling times for the bands ``2% + Y_TOL`` and ``2% - Y_TOL`` (the band edge known to
0.1% of the final value), widened by ``TS_REL`` of itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controlagent.control.evaluator import measure
from controlagent.errors import EvaluationError
from controlagent.control.loopshape import loop_shaping
from controlagent.control.plant import Plant, parse_plant

OVERSHOOT_TOL = 0.1  # percentage points
Y_TOL = 0.001  # fraction of the final value
TS_REL = 1e-3
SAMPLES_PER_DELAY = 400


def reference_step(plant: Plant, num: list[float], den: list[float], blocks: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit step response of the exact delayed loop (strictly proper plant), sampled
    ``SAMPLES_PER_DELAY`` times per delay."""
    from scipy.integrate import solve_ivp
    from scipy.signal import tf2ss

    ag, bg, cg, _ = tf2ss(plant.num, plant.den)
    ak, bk, ck, dk = tf2ss(num, den)
    ng, tau = ag.shape[0], plant.delay
    x = np.zeros(ng + ak.shape[0])

    def u_none(_: float) -> float:
        return 0.0

    u_prev, ts, ys = u_none, [], []
    for j in range(blocks):
        def rhs(t: float, z: np.ndarray, u_del=u_prev) -> np.ndarray:
            e = 1.0 - float(cg[0] @ z[:ng])
            return np.concatenate([ag @ z[:ng] + bg[:, 0] * u_del(t - tau), ak @ z[ng:] + bk[:, 0] * e])

        sol = solve_ivp(rhs, (j * tau, (j + 1) * tau), x, method="DOP853", rtol=1e-8, atol=1e-10,
                        dense_output=True)
        x = sol.y[:, -1]
        t = np.linspace(j * tau, (j + 1) * tau, SAMPLES_PER_DELAY + 1)
        ts.append(t)
        ys.append(cg[0] @ sol.sol(t)[:ng])

        def u_of(s: float, dense=sol.sol) -> float:
            z = dense(s)
            return float(ck[0] @ z[ng:] + dk[0, 0] * (1.0 - cg[0] @ z[:ng]))

        u_prev = u_of
    return np.concatenate(ts), np.concatenate(ys)


def reference_figures(t: np.ndarray, y: np.ndarray, band: float) -> tuple[float, float]:
    """Overshoot (%) and last exit from ``1 ± band`` of a sampled response whose final value is 1."""
    i = int(np.argmax(y))
    peak = y[i]
    if 0 < i < y.size - 1 and y[i - 1] - 2 * y[i] + y[i + 1] < 0:
        a, b, c = y[i - 1], y[i], y[i + 1]
        peak = max(peak, b - (c - a) ** 2 / (8 * (a - 2 * b + c)))
    err = np.abs(y - 1.0) - band
    k = np.flatnonzero(err > 0)[-1]
    assert k + 1 < y.size, "the reference horizon is too short"
    ts = t[k] + err[k] * (t[k + 1] - t[k]) / (err[k] - err[k + 1]) if t[k + 1] > t[k] else t[k]
    return max(0.0, (peak - 1.0) * 100.0), float(ts)


@st.composite
def delayed_loops(draw: st.DrawFn) -> tuple[Plant, float, float, float | None]:
    """A first- or second-order plant with a delay (stable or not), and loop-shaping knobs
    from gentle up to small gain margins (omega_L tau near 1) and strong leads (beta_l to 40)."""
    tau = draw(st.floats(0.05, 1.0))
    a = draw(st.one_of(st.just(0.0), st.floats(0.02, 4.0), st.floats(-0.5, -0.02))) / tau
    den = [1.0, a] if draw(st.booleans()) else list(np.convolve([1.0, a], [1.0, draw(st.floats(0.5, 20.0)) / tau]))
    den = [c if abs(c) > 1e-9 else 0.0 for c in den]  # poles at ±p: a true zero, not rounding's 1e-16
    plant = Plant.from_coeffs([draw(st.floats(0.1, 10.0))], den, tau)
    omega_l = draw(st.floats(0.1, 1.1)) / tau
    beta_l = draw(st.one_of(st.none(), st.floats(1.5, 40.0)))
    return plant, omega_l, draw(st.floats(0.5, 8.0)), beta_l


def check_against_exact_integration(loop: tuple[Plant, float, float, float | None]) -> None:
    """The evaluator's overshoot and settling time of one random loop, against the reference."""
    plant, omega_l, beta_b, beta_l = loop
    k = loop_shaping(plant, omega_l, beta_b, beta_l)
    try:
        perf = measure(plant, k)
    except EvaluationError:
        assume(False)
        return
    assume(perf.stable and perf.settling_time is not None and perf.settling_time < 30 * plant.delay)
    blocks = math.ceil(1.5 * perf.settling_time / plant.delay) + 4
    t, y = reference_step(plant, k.num, k.den, blocks)
    while np.argmax(y) > 0.75 * y.size and y.max() > 1:  # a late, slow peak: look further
        blocks *= 2
        t, y = reference_step(plant, k.num, k.den, blocks)
    os_ref, _ = reference_figures(t, y, 0.02)
    _, ts_early = reference_figures(t, y, 0.02 + Y_TOL)
    _, ts_late = reference_figures(t, y, 0.02 - Y_TOL)
    assert perf.overshoot == pytest.approx(os_ref, abs=OVERSHOOT_TOL)
    assert ts_early * (1 - TS_REL) <= perf.settling_time <= ts_late * (1 + TS_REL)
    assert perf.time_model == "exact"


LOOSE = [HealthCheck.filter_too_much, HealthCheck.too_slow]


@settings(max_examples=25, deadline=None, suppress_health_check=LOOSE)
@given(delayed_loops())
def test_delayed_time_figures_agree_with_exact_integration(loop: tuple[Plant, float, float, float | None]) -> None:
    check_against_exact_integration(loop)


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=LOOSE)
@given(delayed_loops())
def test_200_delayed_loops_agree_with_exact_integration(loop: tuple[Plant, float, float, float | None]) -> None:
    """The acceptance run of issue 17 (about four minutes on two busy cores)."""
    check_against_exact_integration(loop)


def test_issue_17_reproduction_overshoots_as_the_exact_loop():
    """Padé-5 said 36.9% here; the exact delayed loop overshoots 42.6%."""
    g = parse_plant("exp(-0.15292s)/(s-0.3531)")
    k = loop_shaping(g, 6.0988, 0.88105, 17.3135)
    perf = measure(g, k)
    t, y = reference_step(g, k.num, k.den, 50)
    os_ref, ts_ref = reference_figures(t, y, 0.02)
    assert os_ref == pytest.approx(42.59, abs=0.02)
    assert perf.overshoot == pytest.approx(os_ref, abs=OVERSHOOT_TOL) and perf.overshoot > 40
    assert perf.settling_time == pytest.approx(ts_ref, rel=1e-3)


@pytest.mark.parametrize("order", range(1, 9))
def test_every_allowed_pade_order_gives_the_same_exact_time_figures(order):
    g = parse_plant("exp(-0.15292s)/(s-0.3531)")
    k = loop_shaping(g, 6.0988, 0.88105, 17.3135)
    ref = measure(g, k)
    perf = measure(g, k, pade_order=order)
    assert perf.stable and perf.overshoot == ref.overshoot and perf.settling_time == ref.settling_time


@pytest.mark.parametrize("order", [0, 9, 12, 2.0, True])
def test_pade_orders_outside_the_sound_range_are_refused(order):
    g = parse_plant("exp(-0.1s)/(s+1)")
    with pytest.raises(EvaluationError, match="Padé order must be an integer from 1 to 8"):
        measure(g, loop_shaping(g, 2.0, 2.0), pade_order=order)
