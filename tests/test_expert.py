"""The rule-based expert engineer: correct designs, deterministic, sensible reactions."""

import math
from pathlib import Path
from types import SimpleNamespace

import pytest

from controlagent.agents.expert import MAX_DESIGN_CHARS, Attempt, Proposal, candidates, propose
from controlagent.control.evaluator import measure
from controlagent.control.loopshape import loop_shaping
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements, assess
from controleval.generate import generate
from controleval.tasks import load_task_file

from controlagent.agents.loop import LoopOptions, run_design
from controlagent.agents.proposers import RuleProposer


def run_expert(task, budget=None, gain_margin=False):
    """The expert through the real agent loop: (success, iterations, attempts)."""
    plant, req = task if isinstance(task, tuple) else (
        task.plant, task.requirements_with_gain_margin() if gain_margin else task.requirements)
    result = run_design(plant, req, RuleProposer("expert"), options=LoopOptions(max_iter=budget))
    return result.success, result.iterations, result.attempts

DEMO = parse_plant("19.95/(s+0.3897)")
DEMO_REQ = Requirements(71.54, 0.005, 3.726, 1e-4)


def measured(plant, req, parameter):
    """An Attempt measured from scratch, as the loop's memory would hold it."""
    perf = measure(plant, loop_shaping(plant, *parameter))
    return Attempt(list(parameter), perf, assess(perf, req))


def check_bounds(agent, p: Proposal):
    assert len(p.parameter) == (3 if agent in (3, 4, 6) else 2)
    assert 0 < p.parameter[0] <= 1e4
    assert 0 <= p.parameter[1] <= 100
    if len(p.parameter) == 3:
        assert 1 <= p.parameter[2] <= 100
    assert all(isinstance(v, float) and math.isfinite(v) for v in p.parameter)
    assert 0 < len(p.design) <= MAX_DESIGN_CHARS


def test_solves_the_demo_plant_verified_from_scratch():
    ok, k, attempts = run_expert((DEMO, DEMO_REQ), 10)
    assert ok and k == 1
    perf = measure(DEMO, loop_shaping(DEMO, *attempts[-1].parameter))
    assert perf.stable
    assert perf.phase_margin >= 71.54
    assert 0.005 <= perf.settling_time <= 3.726
    assert perf.steadystate_error <= 1e-4


def test_deterministic():
    history = [measured(DEMO, DEMO_REQ, [0.5, 1.0])]
    assert propose(1, DEMO, DEMO_REQ, []) == propose(1, DEMO, DEMO_REQ, [])
    assert propose(1, DEMO, DEMO_REQ, history) == propose(1, DEMO, DEMO_REQ, list(history))


@pytest.mark.parametrize("agent", [1, 2, 3, 4, 5, 6])
def test_parameter_count_and_bounds_per_agent(agent):
    plants = {1: DEMO, 2: parse_plant("3/(s-2)"), 3: parse_plant("4/(s^2+0.8s+4)"),
              4: parse_plant("10/((s+1)(s-2))"), 5: parse_plant("8.79*exp(-0.14s)/(s+4)"),
              6: parse_plant("225/(s^3+14.2s^2+46s+40)")}
    req = Requirements(50, 0.05, 5.0, 1e-2)
    first = propose(agent, plants[agent], req, [])
    check_bounds(agent, first)
    second = propose(agent, plants[agent], req, [measured(plants[agent], req, first.parameter)])
    check_bounds(agent, second)


def test_too_slow_raises_omega_and_quotes_the_numbers():
    slow = measured(DEMO, DEMO_REQ, [0.5, 1.3])
    ts = slow.performance.settling_time
    assert ts > DEMO_REQ.settling_time_max
    p = propose(1, DEMO, DEMO_REQ, [slow])
    assert p.parameter[0] > 0.5
    assert f"{ts:.3g}" in p.design and "3.73" in p.design and "raise omega_L" in p.design


def test_too_fast_lowers_omega():
    req = Requirements(60, 2.0, 10.0, 1e-4)
    fast = measured(DEMO, req, [20.0, 52.0])
    assert fast.performance.settling_time < 2.0
    p = propose(1, DEMO, req, [fast])
    assert p.parameter[0] < 20.0
    assert "under the 2 s minimum" in p.design and "lower omega_L" in p.design


def test_short_phase_margin_adds_phase():
    plant = parse_plant("2/(s^2+3s+2)")
    req = Requirements(60, 0.05, 8.0, 1e-4)
    short = measured(plant, req, [3.0, 3.162, 1.0])
    assert short.performance.stable and short.performance.phase_margin < 60
    assert short.assessment.failed == ["phase_margin"]
    w, bb, bl = propose(3, plant, req, [short]).parameter
    assert bl > 1.0 or bb > 3.162 or w < 3.0
    expected_pm = measure(plant, loop_shaping(plant, w, bb, bl)).phase_margin
    assert expected_pm >= 60


def test_short_phase_margin_on_a_pi_loop_raises_beta_b():
    plant = parse_plant("3/(s-2)")
    req = Requirements(70, 0.001, 2.0, 1e-4)
    short = measured(plant, req, [10.0, 1.0])
    assert short.performance.stable and short.performance.phase_margin < 70
    w, bb = propose(2, plant, req, [short]).parameter
    assert bb > 1.0
    assert "short of 70" in propose(2, plant, req, [short]).design


def test_unstable_loop_moves_toward_the_stability_bound():
    plant = parse_plant("3/(s-2)")
    req = Requirements(50, 0.001, 2.0, 1e-4)
    unstable = measured(plant, req, [0.5, 3.162])
    assert not unstable.performance.stable
    p = propose(2, plant, req, [unstable])
    assert p.parameter[0] > 2.0
    assert "unstable" in p.design
    assert measure(plant, loop_shaping(plant, *p.parameter)).stable

    delayed = parse_plant("2*exp(-0.5s)/(s+1)")
    req = Requirements(30, 2.0, 20.0, 1e-2)
    too_far = measured(delayed, req, [6.0, 6.0])
    assert not too_far.performance.stable
    q = propose(5, delayed, req, [too_far])
    assert q.parameter[0] < 6.0


def test_invalid_answer_in_history_restarts_from_the_rules():
    first = propose(1, DEMO, DEMO_REQ, [])
    again = propose(1, DEMO, DEMO_REQ, [Attempt([], None, None)])
    assert again.parameter == first.parameter
    assert "could not be turned into a controller" in again.design


def test_first_order_rules_of_thumb():
    p = propose(1, DEMO, DEMO_REQ, [])
    w, bb = p.parameter
    assert bb == pytest.approx(1.02 * w / 0.3897, rel=1e-3)  # PI zero just below the plant pole
    q = propose(2, parse_plant("3/(s-2)"), Requirements(50, 0.001, 2.0, 1e-4), [])
    assert q.parameter[0] > 2.5 * 2
    d = propose(5, parse_plant("8.79*exp(-0.14s)/(s+4)"), Requirements(30, 0.6, 6.5, 1e-2), [])
    assert d.parameter[0] < math.pi / (4 * 0.14)


def test_unreachable_margin_stays_in_bounds_and_says_so():
    plant = parse_plant("8.33/(s-16)")
    req = Requirements(89.9, 1e-4, 0.08, 1e-4)  # a PI loop around s = 16 tops out near 89.4 deg
    ok, k, attempts = run_expert((plant, req), 5)
    assert not ok and k == 5
    assert all(0 < a.parameter[0] <= 1e4 and a.parameter[1] <= 100 for a in attempts)
    assert "No crossover gives 89.9 deg" in propose(2, plant, req, attempts).design


def test_gain_margin_requirement_is_met_when_asked():
    task = generate(0, 10)["second_order_stable_fast"][8]
    ok, _, attempts = run_expert(task, gain_margin=True)
    assert ok and attempts[-1].performance.gain_margin >= task.gain_margin_min


def test_success_rate_on_a_generated_sample():
    tasks = generate(0, 5)
    stable_types = [t for t in tasks if "stable" in t and "unstable" not in t]
    results = {t: [run_expert(task) for task in items] for t, items in tasks.items()}
    for t in stable_types:
        assert all(ok for ok, _, _ in results[t]), t
    everything = [ok for runs in results.values() for ok, _, _ in runs]
    assert sum(everything) / len(everything) >= 0.95
    first_order = [k for t in stable_types if t.startswith("first") for ok, k, _ in results[t]]
    assert sum(first_order) / len(first_order) < 1.78
    for t, items in tasks.items():
        for task, (_, k, attempts) in zip(items, results[t]):
            for i in range(k):
                check_bounds(task.agent, propose(task.agent, task.plant, task.requirements, attempts[:i]))


# --------------------------------------------------------------------------- out of reach, stalled searches

HIGHER_ORDER = load_task_file(Path(__file__).resolve().parents[1] / "controleval" / "data" / "higher_order_data.json",
                              "higher_order")


def run_paper(task, budget=None):
    """The paper protocol: the expert's own propose, no design table in the loop."""
    result = run_design(task.plant, task.requirements, RuleProposer("expert"),
                        options=LoopOptions(max_iter=budget, protocol="paper"))
    return result.success, result.iterations, result.attempts


def test_out_of_reach_settling_time_never_lowers_omega_and_says_so():
    plant = parse_plant("5/(s+2)")
    req = Requirements(89.9, 0.005, 0.01, 1e-4)  # PM 89.9 caps omega_L near 240: Ts >= 0.016 s
    ok, k, attempts = run_expert((plant, req), 6)
    assert not ok and k == 6
    omegas = [a.parameter[0] for a in attempts]
    for a, b, att in zip(omegas, omegas[1:], attempts):
        assert att.performance.settling_time > req.settling_time_max
        assert b >= a, omegas
    assert omegas[-1] > omegas[0]  # it did push the bandwidth past the padded range
    assert all(a.performance.phase_margin >= 89.9 for a in attempts)
    assert "out of reach" in propose(1, plant, req, attempts).design


@pytest.mark.parametrize("task_id", [28, 40])
def test_curated_higher_order_tasks_the_first_split_could_not_settle(task_id):
    task = next(t for t in HIGHER_ORDER if t.id == task_id)
    ok, k, attempts = run_paper(task)
    assert ok, [a.parameter for a in attempts]
    # the last design is the second split: PI zero up at the crossover, the phase from the lead
    assert attempts[-1].parameter[1] < 3.16 and attempts[-1].parameter[2] > 1.0
    for i in range(k):
        rows, pick = candidates(task.agent, task.plant, task.requirements, attempts[:i])
        assert rows[pick].parameter == propose(task.agent, task.plant, task.requirements, attempts[:i]).parameter
    switch = next(propose(task.agent, task.plant, task.requirements, attempts[:i]).design for i in range(k)
                  if "PI zero on the crossover" in propose(task.agent, task.plant, task.requirements, attempts[:i]).design)
    assert "cannot settle in time" in switch and len(switch) <= MAX_DESIGN_CHARS


def test_fresh_seed_sample_per_type():
    tasks = generate(7, 4)
    for t, items in tasks.items():
        assert all(run_paper(task)[0] for task in items), t


@pytest.mark.slow
def test_curated_higher_order_set_at_least_98_percent():
    results = [run_paper(t)[0] for t in HIGHER_ORDER]
    assert sum(results) >= 49, [t.id for t, ok in zip(HIGHER_ORDER, results) if not ok]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [7, 8])
def test_fresh_seed_every_type_at_least_98_percent(seed):
    for t, items in generate(seed).items():
        ok = [run_paper(task)[0] for task in items]
        assert sum(ok) >= 0.98 * len(ok), (t, sum(ok))


# --------------------------------------------------------------------------- the family search, the last resort

#: A one-second delay cannot settle in 1.5 s: no design of the family meets this window.
IMPOSSIBLE = (parse_plant("2*exp(-1s)/((s+1)(0.5s+1))"), Requirements(45, 0.1, 1.5, 1e-4))


def test_no_design_is_said_plainly_with_the_fastest_design_at_the_pm_bound():
    plant, req = IMPOSSIBLE
    result = run_design(plant, req, RuleProposer("expert"), options=LoopOptions(max_iter=4, protocol="paper"))
    assert not result.success and result.iterations == 4
    last = result.attempts[-1]
    assert last.design.startswith("No design of this structure that I could find meets every requirement")
    assert "the fastest that keeps PM >= 45 deg settles in" in last.design and len(last.design) <= MAX_DESIGN_CHARS
    assert last.performance.phase_margin >= 45 and last.performance.settling_time > req.settling_time_max
    kept = [a.performance.settling_time for a in result.attempts
            if a.performance.stable and a.performance.phase_margin >= 45]
    assert last.performance.settling_time == min(kept)  # the best trade-off of everything measured
    # the design table offers the same design as the expert's row, saying the same
    rows, pick = candidates(plant.agent, plant, req, result.attempts[:-1], budget=4)
    assert rows[pick].parameter == last.parameter
    assert rows[pick].rule.startswith("no design of this structure meets every requirement")


def test_the_family_search_waits_until_the_bandwidth_search_has_stalled():
    plant, req = IMPOSSIBLE
    _, _, attempts = run_expert((plant, req), 2)
    assert "family" not in propose(plant.agent, plant, req, attempts[:1]).design  # 29 iterations still to go
    assert propose(plant.agent, plant, req, attempts[:1], budget=2).design.startswith("No design")


def test_the_family_search_finds_the_classic_design_the_bandwidth_search_missed():
    """A SOPDT loop whose PI zero must sit above the crossover (SIMC's tau_I < 1/omega_L): the search's SIMC seed meets it."""
    plant = parse_plant("4.69155*exp(-0.817166s)/(s^2+3.03263s+2.02019)")
    req = Requirements(45, 0.648, 9.71, 1e-4)
    ok, k, attempts = run_paper(SimpleNamespace(plant=plant, requirements=req))
    assert ok and k == 30
    assert "seeded by classic rules: SIMC PI" in attempts[-1].design
    assert attempts[-1].parameter[1] < 1.0  # beta_b < 1: the integral zero above the crossover
    assert all("family" not in a.design for a in attempts[:-1])
