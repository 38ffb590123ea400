"""The evaluator against closed forms, python-control, and dense independent simulation."""

import json
import math

import control as ct
import numpy as np
import pytest
from hypothesis import given, strategies as st
from scipy.integrate import solve_ivp
from scipy.signal import tf2ss

from controlagent.control.evaluator import measure, pade
from reference import expm_step, grid_figures, rk4_step
from controlagent.control.loopshape import Controller, loop_shaping
from controlagent.control.plant import Plant, parse_plant


def dense_settling(plant: Plant, k: Controller, t_end: float, n: int = 1_000_001) -> float:
    """Independent reference: an adaptive ODE solve (DOP853, rtol 1e-12) of the closed
    loop, sampled on a dense long grid."""
    T = ct.feedback(ct.tf(plant.num, plant.den) * ct.tf(k.num, k.den))
    num, den = T.num[0][0], T.den[0][0]
    a, b, c, d = tf2ss(num, den)
    sol = solve_ivp(lambda t, x: a @ x + b[:, 0], (0, t_end), np.zeros(a.shape[0]), method="DOP853",
                    rtol=1e-12, atol=1e-14, dense_output=True)
    t = np.linspace(0, t_end, n)
    y = (c @ sol.sol(t))[0] + d[0, 0]
    return grid_figures(t, y, float(np.polyval(num, 0) / np.polyval(den, 0)))["settling_time"]


# ----------------------------------------------------------------------------- closed forms

@pytest.mark.parametrize("a, b, kgain", [(1.0, 1.0, 2.0), (19.95, 0.3897, 0.2), (3.0, 10.0, 7.5)])
def test_first_order_pi_cancelling_pole_is_analytic(a, b, kgain):
    """K = k (s+b)/s on a/(s+b) gives L = k a/s: PM 90, wc = ka, Ts = ln(50)/(ka)."""
    g = Plant.from_coeffs([a], [1, b])
    perf = measure(g, Controller.from_coeffs([kgain, kgain * b], [1, 0]))
    wc = kgain * a
    assert perf.stable
    assert perf.phase_margin == pytest.approx(90.0, abs=1e-9)
    assert perf.gain_crossover == pytest.approx(wc, rel=1e-12)
    assert perf.gain_margin == math.inf and perf.phase_crossover is None
    assert perf.settling_time == pytest.approx(math.log(50) / wc, rel=1e-9)
    assert perf.rise_time == pytest.approx(math.log(9) / wc, rel=1e-3)
    assert perf.overshoot == pytest.approx(0.0, abs=1e-9)
    assert perf.steadystate_error == 0.0


def test_loop_shaping_pi_with_matching_zero_matches_closed_form():
    """beta_b = omega_L / B puts the PI zero on the plant pole: same closed form."""
    g = parse_plant("19.95/(s+0.3897)")
    wl = 2.5
    perf = measure(g, loop_shaping(g, wl, wl / 0.3897))
    assert perf.gain_crossover == pytest.approx(wl, rel=1e-12)
    assert perf.phase_margin == pytest.approx(90.0, abs=1e-9)
    assert perf.settling_time == pytest.approx(math.log(50) / wl, rel=1e-9)


@pytest.mark.parametrize("zeta, wn", [(0.3, 2.0), (0.5, 1.0), (0.7, 10.0)])
def test_standard_second_order_loop(zeta, wn):
    """L = wn^2/(s(s + 2 zeta wn)): textbook crossover, phase margin and overshoot."""
    g = Plant.from_coeffs([wn * wn], [1, 2 * zeta * wn, 0])
    perf = measure(g, Controller.from_coeffs([1], [1]))
    x = math.sqrt(math.sqrt(1 + 4 * zeta ** 4) - 2 * zeta ** 2)
    assert perf.gain_crossover == pytest.approx(wn * x, rel=1e-10)
    assert perf.phase_margin == pytest.approx(math.degrees(math.atan(2 * zeta / x)), rel=1e-10)
    assert perf.overshoot == pytest.approx(100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)), rel=1e-6)
    assert perf.settling_time == pytest.approx(dense_settling(g, Controller.from_coeffs([1], [1]), 40 / (zeta * wn)), rel=1e-5)


# ----------------------------------------------------------------------------- python-control

DESIGNS = [
    ("19.95/(s+0.3897)", 3.0, 3.16, None),
    ("225/(s^3+14.2s^2+46s+40)", 3.0, 3.0, 3.0),
    ("4/(s^2+1.2s+4)", 2.0, 3.0, 2.0),
    ("10/((s+1)(s-2))", 10.0, 3.0, 4.0),
    ("3/(s-2)", 6.0, 3.0, None),
    ("(s+3)/((s+1)(s^2+2s+5))", 4.0, 2.0, 3.0),
]


@pytest.mark.parametrize("text, wl, bb, bl", DESIGNS)
def test_matches_python_control_on_stable_designs(text, wl, bb, bl):
    g = parse_plant(text)
    k = loop_shaping(g, wl, bb, bl)
    perf = measure(g, k)
    L = ct.tf(g.num, g.den) * ct.tf(k.num, k.den)
    gm, pm, _, wpc, wgc, _ = ct.stability_margins(L)
    assert perf.stable
    assert perf.phase_margin == pytest.approx(pm, abs=1e-6)
    assert perf.gain_crossover == pytest.approx(wgc, rel=1e-6)
    poles = np.sort_complex(ct.feedback(L).poles())
    assert np.allclose(np.sort_complex(np.array(perf.closed_loop_poles)), poles, rtol=1e-8)
    if math.isfinite(perf.gain_margin) and gm > 1:
        assert perf.gain_margin == pytest.approx(20 * math.log10(gm), abs=1e-6)
        assert perf.phase_crossover == pytest.approx(wpc, rel=1e-6)
    ts_dense = dense_settling(g, k, 30 * perf.settling_time)
    assert perf.settling_time == pytest.approx(ts_dense, rel=1e-4)
    info = ct.step_info(ct.feedback(L), T=np.linspace(0, 30 * perf.settling_time, 300_001))
    assert perf.overshoot == pytest.approx(info["Overshoot"], abs=1e-3)
    assert perf.rise_time == pytest.approx(info["RiseTime"], rel=1e-3)


def test_long_pi_tail_where_python_control_default_step_info_is_wrong():
    """A slow closed-loop pole almost cancelled by the PI zero leaves a ~3% tail.

    python-control's default horizon stops before the tail enters the 2% band and
    reports NaN; a dense long simulation agrees with our modal answer.
    """
    g = Plant.from_coeffs([0.9368514162695847], [1, 0.9368514162695847])
    k = loop_shaping(g, 49.5895655552088, 21.632603482095654)
    perf = measure(g, k)
    T = ct.feedback(ct.tf(g.num, g.den) * ct.tf(k.num, k.den))
    default = ct.step_info(T)["SettlingTime"]
    dense = dense_settling(g, k, 20.0)
    assert perf.settling_time == pytest.approx(dense, rel=1e-6)
    assert not (default == pytest.approx(dense, rel=0.02))  # NaN or far off


def test_oscillatory_design_where_default_grid_quantises_ts():
    g = Plant.from_coeffs([2.188384845451645], [1, 2.188384845451645])
    k = loop_shaping(g, 42.33212211558327, 0.26159673663692184)
    perf = measure(g, k)
    T = ct.feedback(ct.tf(g.num, g.den) * ct.tf(k.num, k.den))
    dense = dense_settling(g, k, 20.0)
    assert perf.settling_time == pytest.approx(dense, rel=1e-6)
    assert abs(ct.step_info(T)["SettlingTime"] - dense) / dense > 0.05


# ----------------------------------------------------------------------------- crossovers

def test_multiple_gain_crossovers_near_a_lightly_damped_resonance():
    """A resonance at 5 rad/s pokes |L| above 1 again: three crossovers, all found."""
    g = Plant.from_coeffs([1.0], [1, 0.1, 25])
    k = Controller.from_coeffs([17.0, 17.0], [1, 0])
    perf = measure(g, k)
    w = np.geomspace(0.01, 100, 400_001)
    mag = np.abs(g.response(w) * k.response(w))
    dense_crossings = w[np.flatnonzero(np.diff(np.sign(mag - 1)))]
    assert len(perf.gain_crossovers) == len(dense_crossings) == 3
    assert np.allclose(perf.gain_crossovers, dense_crossings, rtol=1e-4)
    wf = np.geomspace(0.01, 100, 20_001)
    frd = ct.frd(g.response(wf) * k.response(wf), wf)
    _, pms, _, _, wcs, _ = ct.stability_margins(frd, returnall=True)
    assert np.allclose(np.sort(wcs), perf.gain_crossovers, rtol=1e-4)
    assert np.allclose(np.array(pms)[np.argsort(wcs)], perf.phase_margins, atol=1e-2)
    i = int(np.argmin(np.abs(perf.phase_margins)))
    assert perf.phase_margin == perf.phase_margins[i]
    assert perf.gain_crossover == perf.gain_crossovers[i]


def test_phase_margin_uses_wrapped_convention_not_signed_minimum():
    """A crossover at L = 1∠+14° wraps to -166°, which is far from -1, not the worst."""
    from controlagent.control.margins import _wrap_pm

    assert _wrap_pm(14.0) == pytest.approx(-166.0)
    assert _wrap_pm(-120.0) == pytest.approx(60.0)
    assert _wrap_pm(-190.0) == pytest.approx(-10.0)


# ----------------------------------------------------------------------------- delay

def test_delay_margins_are_exact_and_differ_from_pade():
    g = parse_plant("8.79*exp(-0.14s)/(s+4)")
    k = loop_shaping(g, 4.0, 2.0)
    perf = measure(g, k)
    wc = perf.gain_crossover
    assert wc == pytest.approx(4.0, rel=1e-12)
    rational = g.num[0] / (1j * wc + 4) * k.response(wc)
    exact_pm = 180 + math.degrees(np.angle(rational)) - math.degrees(wc * 0.14)
    assert perf.phase_margin == pytest.approx(exact_pm, abs=1e-9)
    wp = perf.phase_crossover
    lw = g.response(wp) * k.response(wp)
    assert abs(lw.imag) < 1e-9 * abs(lw) and lw.real < 0
    assert perf.gain_margin == pytest.approx(-20 * math.log10(abs(lw)), abs=1e-9)
    n1, d1 = pade(0.14, 1)
    L1 = ct.tf(g.num, g.den) * ct.tf(n1, d1) * ct.tf(k.num, k.den)
    gm1, pm1, *_ = ct.stability_margins(L1)
    assert pm1 != pytest.approx(perf.phase_margin, abs=1e-3)  # a Padé-1 model is visibly off
    n5, d5 = pade(0.14, 5)
    _, pm5, *_ = ct.stability_margins(ct.tf(g.num, g.den) * ct.tf(n5, d5) * ct.tf(k.num, k.den))
    assert pm5 == pytest.approx(perf.phase_margin, abs=1e-3)


def test_pade_matches_python_control():
    for order in (1, 3, 5):
        n, d = pade(0.3, order)
        cn, cd = ct.pade(0.3, order)
        assert np.allclose(n, np.array(cn) / cd[0]) and np.allclose(d, np.array(cd) / cd[0])


@pytest.mark.parametrize("order, tol", [(5, 0.005), (1, 0.2)])
def test_pade_step_vs_exact_delayed_simulation(order, tol):
    """Padé-5 is within 0.5% of an exact delayed simulation in Ts and 3% of y(t) (the gap
    sits just after the dead time, which no rational model reproduces); Padé-1 is worse.
    The evaluator's own figure comes from the exact delay whatever the order."""
    g = parse_plant("2*exp(-0.5s)/(s+1)")
    k = loop_shaping(g, 0.9, 1.5)
    perf = measure(g, k, pade_order=order)
    t, y = rk4_step(g.num, g.den, k.num, k.den, g.delay, 8 * perf.settling_time, 0.5 / 400)
    ts_exact = grid_figures(t, y, 1.0)["settling_time"]
    pn, pd = pade(g.delay, order)
    num = np.convolve(np.convolve(g.num, k.num), pn)
    den = np.polyadd(np.convolve(np.convolve(g.den, k.den), pd), num)
    tp, yp = expm_step(num, den, float(t[-1]), t.size)
    ts_pade = grid_figures(tp, yp, 1.0)["settling_time"]
    gap = abs(ts_pade - ts_exact) / ts_exact
    assert perf.time_model == "exact" and perf.settling_time == pytest.approx(ts_exact, rel=2e-3)
    curve_gap = float(np.max(np.abs(yp - y)))
    print(f"Padé-{order}: Ts {ts_pade:.4f} vs exact {ts_exact:.4f} ({gap:.2%}), max |dy| {curve_gap:.4f}")
    assert gap < tol
    if order == 5:
        assert curve_gap < 0.03
    else:
        assert curve_gap > 0.05


# ----------------------------------------------------------------------------- unstable

def test_unstable_design_has_verdict_and_no_numbers():
    g = parse_plant("10/((s+1)(s-2))")
    perf = measure(g, loop_shaping(g, 0.5, 3.0, 2.0))
    assert not perf.stable
    assert perf.settling_time is None and perf.overshoot is None and perf.steadystate_error is None
    assert any("unstable" in n for n in perf.notes)
    json.dumps(perf.to_dict(), allow_nan=False)


def test_unstable_plant_stabilised_needs_positive_gain():
    g = parse_plant("3/(s-2)")
    k = loop_shaping(g, 6.0, 3.0)
    assert k.params["Kp"] > 0
    perf = measure(g, k)
    assert perf.stable and perf.settling_time > 0
    assert perf.gain_margin == math.inf and perf.gain_margin_lower < 0


def test_marginally_stable_loop_is_not_stable():
    g = Plant.from_coeffs([1.0], [1, 0, 1])
    perf = measure(g, Controller.from_coeffs([0.5], [1]))
    assert not perf.stable and perf.settling_time is None


def test_stability_margin_option():
    g = Plant.from_coeffs([1.0], [1, 0.005])
    k = Controller.from_coeffs([0.001], [1])
    assert measure(g, k).stable
    assert not measure(g, k, stability_margin=0.01).stable


# ----------------------------------------------------------------------------- properties

knob = st.floats(min_value=0.05, max_value=50)


@given(st.sampled_from(["19.95/(s+0.3897)", "3/(s-2)", "4/(s^2+0.4s+4)", "10/((s+1)(s-2))",
                        "8.79*exp(-0.14s)/(s+4)", "225/(s^3+14.2s^2+46s+40)", "(s-1)/((s+2)(s+3)(s+4))"]),
       knob, st.floats(min_value=0, max_value=20), st.one_of(st.none(), st.floats(min_value=1, max_value=20)))
def test_random_designs_never_raise_or_produce_nan(text, wl, bb, bl):
    g = parse_plant(text)
    perf = measure(g, loop_shaping(g, wl, bb, bl))
    d = perf.to_dict()
    json.dumps(d, allow_nan=False)
    if perf.stable and perf.settling_time is not None:
        assert perf.settling_time >= 0 and perf.overshoot >= 0
    else:
        assert perf.settling_time is None
    assert not math.isnan(perf.phase_margin) and not math.isnan(perf.gain_margin)
