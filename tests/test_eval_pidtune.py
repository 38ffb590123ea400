"""The PID tuner baseline: closed-form crossover and margin, the fallbacks, per-type sanity."""

import cmath
import math

import numpy as np
import pytest

from controlagent.control.evaluator import measure
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import assess
from controleval import pidtune
from controleval.generate import generate


def loop_at(plant, gains, w):
    return complex(plant.response(w) * gains.controller().response(w))


@pytest.mark.parametrize("plant, wc, pm, kind", [
    ("5/(s+2)", 10.0, 60.0, "PI"),                 # plant lags 79 deg: a PI supplies the rest
    ("4/(s^2+2s+4)", 6.0, 60.0, "PIDF"),           # plant lags ~140 deg: needs the derivative
    ("6/((s+3)(s-1))", 6.0, 55.0, "PIDF"),
    ("8.79*exp(-0.14s)/(s+4)", 3.0, 60.0, "PI"),
])
def test_closed_form_lands_the_crossover_and_phase_exactly(plant, wc, pm, kind):
    g = parse_plant(plant)
    gains = pidtune.tune_at(g, wc, pm)
    assert gains.kind == kind
    L = loop_at(g, gains, wc)
    assert abs(L) == pytest.approx(1.0, rel=1e-9)
    assert math.degrees(cmath.phase(L)) + 180 == pytest.approx(pm, abs=1e-7)
    assert gains.kp > 0 and gains.ki > 0 and gains.kd >= 0


def test_too_little_plant_lag_gives_integral_only_with_more_margin():
    g = parse_plant("5/(s+2)")
    gains = pidtune.tune_at(g, 0.1, 60.0)    # plant lags 3 deg; 120 deg would be needed from K
    assert gains.kind == "I" and abs(loop_at(g, gains, 0.1)) == pytest.approx(1.0)
    assert measure(g, gains.controller()).phase_margin > 85


def test_more_than_ninety_degrees_of_lead_is_out_of_reach():
    g = parse_plant("1/(s+1)^3")              # lags ~240 deg at 10 rad/s
    assert pidtune.tune_at(g, 10.0, 60.0) is None
    assert pidtune.tune(g, 45.0, 10.0).gains is None


def test_crossover_draws_are_seeded_per_task_and_trial():
    a = pidtune.crossover_draw(0, 0, "first_order_stable_fast", 3, (0.01, 1.0))
    assert a == pidtune.crossover_draw(0, 0, "first_order_stable_fast", 3, (0.01, 1.0))
    assert a != pidtune.crossover_draw(0, 1, "first_order_stable_fast", 3, (0.01, 1.0))
    wc, c, ts = a
    assert 3 <= c <= 5 and 0.01 <= ts <= 1.0 and wc == pytest.approx(c / ts)


def test_higher_order_search_finds_a_stable_loop_meeting_the_margin():
    g = parse_plant("20/((s+1)(s+2)(s+5))")
    res = pidtune.tune(g, 45.0, None)
    perf = measure(g, res.gains.controller())
    assert perf.stable and perf.phase_margin >= 45.0
    assert res.wc == pytest.approx(perf.gain_crossover, rel=0.05)


def test_pidtune_per_type_on_a_generated_set_is_sane():
    tasks = generate(0, n=12)
    rates = {}
    for t, items in tasks.items():
        ok = 0
        for task in items:
            r = task.requirements
            wc, _, _ = pidtune.crossover_draw(0, 0, t, task.id, (r.settling_time_min, r.settling_time_max))
            res = pidtune.tune(task.plant, r.phase_margin_min, wc)
            if res.gains is not None:
                ok += assess(measure(task.plant, res.gains.controller()), r).success
        rates[t] = ok / len(items)
    print({t: round(v * 100) for t, v in rates.items()})
    assert rates["first_order_stable_moderate"] >= 0.75 and rates["first_order_w_delay"] >= 0.6
    assert rates["second_order_unstable"] <= 0.5       # two unstable poles defeat a fixed-crossover PID
    assert 0.35 <= np.mean(list(rates.values())) <= 0.85
