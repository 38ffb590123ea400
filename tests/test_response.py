"""The step response and its figures against independent references (``tests/reference.py``).

Families of the PID-tuning literature: lag chains with and without delay, clustered and
repeated closed-loop poles, lightly damped resonances, integrators, small delays against
slow loops, time scales from microseconds to hours. Every figure must agree with a
reference that shares no code with the evaluator: settling time within 1% (or between
the reference's settling times for bands 0.1% of the final value wider and narrower, where
the response grazes the band edge), overshoot within 1% of itself or 0.05 points, phase
margin within 0.1 deg.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controlagent.control import statespace
from controlagent.control.evaluator import measure
from controlagent.control.loopshape import Controller
from controlagent.agents.memory import Attempt, crossover_moves
from controlagent.errors import PlantError
from controlagent.control.plant import Plant, parse_plant
from controlagent.control.requirements import Requirements, assess
from reference import expm_step, grid_figures, grid_phase_margin, rk4_step

FAST = settings(max_examples=6, deadline=None, suppress_health_check=list(HealthCheck))
SLOW = settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))


def agree(perf_ts: float, perf_os: float, t: np.ndarray, y: np.ndarray, final: float) -> None:
    """The evaluator's settling time and overshoot against the reference samples."""
    ref = grid_figures(t, y, final)
    wide, narrow = grid_figures(t, y, final, 0.021)["settling_time"], grid_figures(t, y, final, 0.019)["settling_time"]
    assert ref["settling_time"] is not None, "the reference did not settle within its horizon"
    lo, hi = min(wide, narrow, ref["settling_time"]), max(wide, narrow, ref["settling_time"])
    assert lo * 0.99 <= perf_ts <= hi * 1.01, (perf_ts, ref["settling_time"], lo, hi)
    assert perf_os == pytest.approx(ref["overshoot"], rel=0.01, abs=0.05)


def simc_pi(lags: list[float], delay: float) -> Controller:
    """A SIMC PI for a chain of lags with delay (half rule; tau_c = theta)."""
    lags = sorted(lags, reverse=True)
    t1 = lags[0] + (lags[1] / 2 if len(lags) > 1 else 0.0)
    theta = delay + (lags[1] / 2 if len(lags) > 1 else 0.0) + sum(lags[2:])
    theta = max(theta, 1e-3 * t1)
    kc = t1 / (2 * theta)
    ti = min(t1, 8 * theta)
    return Controller.from_coeffs([kc * ti, kc], [ti, 0])


def lag_chain(lags: list[float], delay: float) -> Plant:
    """The unit-gain lags with delay; a draw outside the input limits is skipped."""
    den = np.array([1.0])
    for t in lags:
        den = np.convolve(den, [t, 1.0])
    try:
        return Plant.from_coeffs([1.0 / den[0]], list(den / den[0]), delay)
    except PlantError:
        assume(False)
        raise


def reference_delayed(plant: Plant, k: Controller, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    speed = max([abs(r) for p in (plant.den, k.den) if len(p) > 1 for r in np.roots(p)] + [1.0 / t_end])
    return rk4_step(plant.num, plant.den, k.num, k.den, plant.delay, t_end, min(0.02 / speed, t_end / 4000))


# --------------------------------------------------------------------------- the loops

def test_delayed_lag_chain_settles_where_the_exact_response_does():
    perf = measure(parse_plant("exp(-s)/(s+1)^3"), Controller.from_coeffs([0.2219, 0.253053], [1, 0]))
    assert perf.stable and perf.unmeasured is None
    assert perf.settling_time == pytest.approx(24.55, rel=3e-3)
    assert perf.phase_margin == pytest.approx(47.99, abs=0.05)


def test_triple_closed_loop_pole_has_its_closed_form_settling_time():
    """The closed loop is exactly 1/(s+1)^3: y = 1 - e^-t (1 + t + t^2/2)."""
    from scipy.optimize import brentq

    perf = measure(parse_plant("1/(s*(s^2+3*s+3))"), Controller.from_coeffs([1], [1]))
    exact = brentq(lambda t: math.exp(-t) * (1 + t + t * t / 2) - 0.02, 3, 20)
    assert perf.settling_time == pytest.approx(exact, rel=1e-9) and perf.overshoot == pytest.approx(0, abs=1e-9)


def test_every_crossover_inside_a_lightly_damped_resonance_is_seen():
    g = parse_plant("100/((s+1)*(s^2+0.04*s+100))")
    perf = measure(g, Controller.from_coeffs([0.0001, 0.83], [1, 0]))
    assert len(perf.gain_crossovers) == 3
    num, den = np.convolve(g.num, [0.0001, 0.83]), np.convolve(g.den, [1, 0])
    assert perf.phase_margin == pytest.approx(grid_phase_margin(num, den, 0.0, 1e-3, 1e3), abs=0.1)
    assert perf.phase_margin < 0


def test_a_crossover_far_below_the_plant_is_found():
    g = Plant.from_coeffs([1e3], [1, 1e3])
    perf = measure(g, Controller.from_coeffs([1e-4], [1, 0]))
    assert perf.gain_crossover == pytest.approx(1e-4, rel=1e-6)
    assert perf.phase_margin == pytest.approx(90.0, abs=0.01)


# --------------------------------------------------------------------------- repeated and clustered poles

@FAST
@given(st.integers(2, 8), st.floats(0.0, 1e-3), st.floats(-1, 1))
def test_repeated_and_clustered_closed_loop_poles(n, spread, where):
    """Closed loop D(0)/D(s) with D's roots -a (1 + k spread): the plant D(0)/(D - D(0)) under K = 1.

    ``a`` spans as many decades as the coefficient limits allow a plant of order n (a^n <= 1e11)."""
    a = 10.0 ** (where * 11 / n)
    roots = [-a * (1 + k * spread) for k in range(n)]
    den = np.poly(roots)
    d0 = den[-1]
    plant_den = den.copy()
    plant_den[-1] = 0.0
    perf = measure(Plant.from_coeffs([d0], list(plant_den)), Controller.from_coeffs([1], [1]))
    assert perf.stable and perf.settling_time is not None
    horizon = (n + 12) / a * 2.5
    t, y = expm_step(np.array([d0]), den, horizon, 20_001)
    agree(perf.settling_time, perf.overshoot, t, y, 1.0)


def test_one_ulp_in_a_coefficient_does_not_flip_the_figures():
    g = parse_plant("exp(-0.5*s)/(s+1)^4")
    k0 = Controller.from_coeffs([0.25, 0.12], [1, 0])
    base = measure(g, k0)
    for bump in (1 + 2.2e-16, 1 - 2.2e-16):
        k = Controller.from_coeffs([0.25 * bump, 0.12], [1, 0])
        other = measure(g, k)
        assert other.stable == base.stable
        assert other.settling_time == pytest.approx(base.settling_time, rel=1e-6)


# --------------------------------------------------------------------------- lag chains with delay

@FAST
@given(st.integers(2, 6), st.floats(-2, 1), st.floats(-3, 3))
def test_delayed_lag_chains_match_rk4(n, log_ratio, log_scale):
    """(s + 1)^-n with a delay from 0.01 to 10 lags, a SIMC PI, any time scale."""
    scale = 10.0 ** log_scale
    plant = lag_chain([scale] * n, scale * 10.0 ** log_ratio)
    k = simc_pi([scale] * n, plant.delay)
    perf = measure(plant, k)
    assume(perf.stable)
    assert perf.settling_time is not None, perf.notes
    t, y = reference_delayed(plant, k, 2.5 * perf.settling_time)
    agree(perf.settling_time, perf.overshoot, t, y, 1.0)


@pytest.mark.slow
@SLOW
@given(st.lists(st.floats(-1.5, 1.0), min_size=1, max_size=4), st.floats(-3, 1))
def test_spread_lags_with_any_delay_match_rk4(log_lags, log_delay):
    lags = [10.0 ** v for v in log_lags]
    plant = lag_chain(lags, 10.0 ** log_delay)
    k = simc_pi(lags, plant.delay)
    perf = measure(plant, k)
    assume(perf.stable)
    assert perf.settling_time is not None, perf.notes
    t, y = reference_delayed(plant, k, 2.5 * perf.settling_time)
    agree(perf.settling_time, perf.overshoot, t, y, 1.0)


def test_small_delay_against_a_slow_loop_is_measured():
    """A delay of 1e-3 s against a loop that settles in about 10 s (1e4 delays)."""
    plant = lag_chain([1.0, 0.5], 1e-3)
    k = Controller.from_coeffs([0.4, 0.4], [1, 0])
    perf = measure(plant, k)
    assert perf.stable and perf.unmeasured is None and perf.settling_time > 5
    t, y = rk4_step(plant.num, plant.den, k.num, k.den, plant.delay, 2 * perf.settling_time, 1e-3)
    agree(perf.settling_time, perf.overshoot, t, y, 1.0)


def test_fast_plant_pole_beside_a_delay():
    plant = lag_chain([1.0, 0.01], 0.3)
    k = simc_pi([1.0, 0.01], 0.3)
    perf = measure(plant, k)
    assert perf.stable and perf.unmeasured is None
    t, y = reference_delayed(plant, k, 2.5 * perf.settling_time)
    agree(perf.settling_time, perf.overshoot, t, y, 1.0)


# --------------------------------------------------------------------------- integrators and resonances

@FAST
@given(st.floats(0.05, 0.3), st.floats(-3, 2))
def test_double_integrator_with_delay_and_lead_matches_rk4(wc_tau, log_delay):
    tau = 10.0 ** log_delay
    wc = wc_tau / tau
    z, p = wc / math.sqrt(10), wc * math.sqrt(10)
    k = Controller.from_coeffs([wc * wc * math.sqrt(10), wc * wc * math.sqrt(10) * z], [1, p])
    plant = Plant.from_coeffs([1.0], [1, 0, 0], tau)
    perf = measure(plant, k)
    assume(perf.stable)
    t, y = reference_delayed(plant, k, 2.5 * perf.settling_time)
    agree(perf.settling_time, perf.overshoot, t, y, 1.0)


@FAST
@given(st.floats(-3, -1), st.floats(0.2, 20), st.floats(0.05, 0.5))
def test_lightly_damped_resonance_matches_references(log_zeta, w_ratio, gain):
    """A lag with a resonance from 0.2x to 20x its corner under a slow integral controller."""
    zeta, wn = 10.0 ** log_zeta, w_ratio
    plant = Plant.from_coeffs([wn * wn], list(np.convolve([1, 1], [1, 2 * zeta * wn, wn * wn])))
    k = Controller.from_coeffs([gain * 0.2 * zeta], [1, 0])
    perf = measure(plant, k)
    num, den = np.convolve(plant.num, k.num), np.convolve(plant.den, k.den)
    pm = grid_phase_margin(num, den, 0.0, 1e-6, 1e3, points=600_000)
    assert perf.phase_margin == pytest.approx(pm, abs=0.1) or (math.isinf(pm) and math.isinf(perf.phase_margin))
    assume(perf.stable)
    char = np.polyadd(den, num)
    horizon = 2.5 * perf.settling_time
    t, y = expm_step(num, char, horizon, int(min(400_000, max(20_001, horizon * wn * 10))))
    agree(perf.settling_time, perf.overshoot, t, y, 1.0)


@given(st.floats(-5.5, 0.3))
@settings(max_examples=10, deadline=None)
def test_figures_scale_with_time(log_scale):
    """A few microseconds (the coefficient limits) to the longest delay allowed (1000 s): the same loop on another time
    scale has the same figures, scaled."""
    a = 10.0 ** log_scale
    base = measure(parse_plant("exp(-0.4*s)/((s+1)*(0.3*s+1))"), Controller.from_coeffs([0.6, 0.5], [1, 0]))
    plant = Plant.from_coeffs([1.0 / (0.3 * a * a)], list(np.array([0.3 * a * a, 1.3 * a, 1.0]) / (0.3 * a * a)), 0.4 * a)
    perf = measure(plant, Controller.from_coeffs([0.6, 0.5 / a], [1, 0]))
    assert perf.settling_time == pytest.approx(base.settling_time * a, rel=1e-4)
    assert perf.overshoot == pytest.approx(base.overshoot, abs=1e-3)
    assert perf.phase_margin == pytest.approx(base.phase_margin, abs=1e-6)


# --------------------------------------------------------------------------- unknown, never "never settles"

def test_a_run_out_of_steps_is_unknown_not_never_settles(monkeypatch):
    monkeypatch.setattr(statespace, "MAX_STEPS", 40)
    plant = lag_chain([1.0, 0.5], 1e-3)
    perf = measure(plant, Controller.from_coeffs([0.4, 0.4], [1, 0]))
    assert perf.stable and perf.settling_time is None and "could not be measured" in perf.unmeasured
    verdict = assess(perf, Requirements(30, 1, 20)).verdicts["settling_time"]
    assert not verdict.ok and "unknown" in verdict.message and "never settles" not in verdict.message
    # a design loop steers by no figure it does not have: the unmeasured design calls for no move
    assert crossover_moves([Attempt(parameter=[1.0, 2.0], performance=perf)], Requirements(30, 1, 20), True) == []


def _quiet_by_rereading(ts: list[np.ndarray], ys: list[np.ndarray], final: float, band: float) -> bool:
    """The definition: the last quarter of the samples so far stays within half the band."""
    t, y = np.concatenate(ts), np.concatenate(ys)
    return bool(np.max(np.abs(y[t >= 0.75 * t[-1]] - final)) < 0.5 * band * abs(final))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.01, 10.0), st.floats(-3.0, 3.0), st.floats(0.0, 0.05)), min_size=1, max_size=40),
       st.sampled_from([1.0, -0.5, 0.0]))
def test_the_quiet_tail_kept_chunk_by_chunk_answers_as_rereading_every_sample(chunks, final) -> None:
    from controlagent.control.response import _QuietTail

    watch, ts, ys, t0 = _QuietTail(final, 0.02), [], [], 0.0
    rng = np.random.default_rng(len(chunks))
    for h, level, noise in chunks:  # chunks of 8 samples at step h, at some level around the final value
        t = t0 + h * np.arange(8)
        y = final + level * np.exp(-t / 20.0) + noise * rng.standard_normal(8)
        ts.append(t)
        ys.append(y)
        watch.add(t, y)
        assert watch.quiet() == _quiet_by_rereading(ts, ys, final, 0.02)
        t0 = t[-1] + h
