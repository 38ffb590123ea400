"""The SIMC tuner and the tuning benchmark whose specs it sets."""

from __future__ import annotations

from pathlib import Path

import pytest
from run_helpers import eval_rows

from controlagent.control.evaluator import measure
from controlagent.control.loopshape import loop_shaping
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import assess
from controleval import simc
from controleval.tasks import dumps_tasks, task_key
from controleval.tuning import FAMILIES, PER_FAMILY, PM_MIN, build_tasks, generate, load_suite, training_tasks


def _close(model: simc.Model, gain: float, n: int, tau1: float, tau2: float, theta: float) -> None:
    got = (model.gain, model.integrators, model.tau1, model.tau2, model.theta)
    assert got == pytest.approx((gain, n, tau1, tau2, theta), rel=1e-4, abs=1e-9)  # repeated roots carry ~1e-5 of rounding


def test_simc_pi_for_an_fopdt_by_hand() -> None:
    # 2 e^{-0.5 s}/(4 s + 1), tau_c = theta = 0.5: Kc = 4/(2 (0.5 + 0.5)) = 2, tau_I = min(4, 4 * 1) = 4
    plant = parse_plant("2*exp(-0.5s)/(4s+1)")
    model = simc.choose(plant)
    _close(model, 2.0, 0, 4.0, 0.0, 0.5)
    t = simc.rules(model, simc.base_tau_c(model))
    assert t.kind == "PI" and (t.kc, t.tau_i, t.tau_d) == pytest.approx((2.0, 4.0, 0.0))


def test_simc_pid_for_an_sopdt_by_hand() -> None:
    # e^{-0.2 s}/((5 s + 1)(s + 1)): tau2 = 1 > theta = 0.2, so PID; tau_c = 0.2:
    # Kc = 5/(0.2 + 0.2) = 12.5, tau_I = min(5, 4 * 0.4) = 1.6, tau_D = tau2 = 1
    plant = parse_plant("exp(-0.2s)/((5s+1)(s+1))")
    model = simc.choose(plant)
    _close(model, 1.0, 0, 5.0, 1.0, 0.2)
    t = simc.rules(model, 0.2)
    assert t.kind == "PID" and (t.kc, t.tau_i, t.tau_d) == pytest.approx((12.5, 1.6, 1.0))


def test_half_rule_integrators_and_inverse_response() -> None:
    lags = parse_plant("exp(-0.1s)/((s+1)(0.5s+1)(0.2s+1))")
    _close(simc.reduce(lags, pid=False), 1, 0, 1.25, 0, 0.1 + 0.25 + 0.2)  # half of 0.5 each way, 0.2 whole
    _close(simc.reduce(lags, pid=True), 1, 0, 1.0, 0.6, 0.2)  # half of 0.2 each way
    _close(simc.reduce(parse_plant("(1-2s)/(s+1)^3"), pid=False), 1, 0, 1.5, 0, 2 + 0.5 + 1)
    integ = simc.choose(parse_plant("3*exp(-0.5s)/(s(s+1))"))
    _close(integ, 3, 1, 0, 1.0, 0.5)
    t = simc.rules(integ, 0.5)  # Kc = 1/(3 * 1), tau_I = 4 * 1, tau_D = 1
    assert (t.kc, t.tau_i, t.tau_d) == pytest.approx((1 / 3, 4.0, 1.0))
    double = simc.choose(parse_plant("exp(-1s)/s^2"))
    t = simc.rules(double, 1.0)  # Kc = 1/(4 * 2^2), tau_I = tau_D = 4 * 2
    assert (t.kc, t.tau_i, t.tau_d) == pytest.approx((1 / 16, 8.0, 8.0))
    with pytest.raises(simc.SimcError, match="unstable"):
        simc.choose(parse_plant("1/(s-1)"))


def test_design_is_a_family_design_meeting_the_margin() -> None:
    plant = parse_plant("exp(-0.2s)/((5s+1)(s+1))")
    d = simc.design(plant, 45)
    perf = measure(plant, loop_shaping(plant, *d.knobs))
    assert perf.stable and perf.phase_margin >= 45 and perf.settling_time == pytest.approx(d.performance.settling_time)
    assert d.tuning.tau_c >= d.tuning.model.theta  # detuned, never sped up


def test_shipped_set_covers_every_family_and_each_witness_meets_its_task() -> None:
    suite = load_suite()
    assert tuple(suite) == FAMILIES and all(len(v) == PER_FAMILY for v in suite.values())
    for tasks in suite.values():
        for t in tasks:
            assert t.requirements.phase_margin_min == PM_MIN
            perf = measure(t.plant, loop_shaping(t.plant, *t.witness))
            assert assess(perf, t.requirements).success, t.metadata
            assert perf.settling_time >= t.requirements.settling_time_max / 1.5 * 0.99  # the window ends at 1.5 Ts
    assert all(t.plant.delay == 0 for t in suite["lag_chain"])
    assert all(t.plant.delay > 0 for f in ("lag_chain_delay", "fopdt", "sopdt", "integrating") for t in suite[f])
    assert all(any(z.real > 0 for z in t.plant.zeros) for t in suite["nmp_chain"])
    assert all(sum(abs(p) < 1e-9 for p in t.plant.poles) == 1 for t in suite["integrating"])
    assert all(sum(abs(p) < 1e-9 for p in t.plant.poles) == 2 for t in suite["conditionally_stable"])
    assert all(any(abs(p.imag) > 0 for p in t.plant.poles) for t in suite["lag_resonance"])
    assert all(t.plant.order == 4 for t in suite["four_lags"])
    for family in ("fopdt", "sopdt"):  # the delay-to-lag ratio reaches both ends of [0.01, 10]
        ratios = [t.plant.delay * min(abs(p) for p in t.plant.poles) for t in suite[family]]
        assert min(ratios) < 0.03 and max(ratios) > 3, (family, ratios)
    assert {t.plant.order for t in suite["lag_chain"]} >= {2, 8}


def test_generator_is_seeded_and_training_seeds_never_pose_a_shipped_task() -> None:
    a = generate(3, 1, ("fopdt", "nmp_chain"))
    assert dumps_tasks(a["fopdt"]) == dumps_tasks(generate(3, 1, ("fopdt",))["fopdt"])
    assert dumps_tasks(a["nmp_chain"]) == dumps_tasks(generate(3, 1, ("nmp_chain",))["nmp_chain"])
    assert dumps_tasks(a["fopdt"]) != dumps_tasks(generate(4, 1, ("fopdt",))["fopdt"])
    with pytest.raises(ValueError, match="training seeds"):
        training_tasks(0, 1)
    train = training_tasks(1000, 1, ("sopdt",))
    held = {task_key(t) for ts in load_suite().values() for t in ts}
    assert train["sopdt"] and not held & {task_key(t) for t in train["sopdt"]}


def test_contamination_guard_knows_the_tuning_set() -> None:
    from controlagent.finetune.data import evaluation_keys

    held = evaluation_keys()
    task = load_suite()["sopdt"][2]
    assert held[task_key(task)[:16]] == "builtin:tuning sopdt/2"


@pytest.mark.slow  # SIMC's detuning on 54 plants: a few minutes
def test_shipped_set_is_what_build_tasks_writes() -> None:
    data = Path(__file__).parents[1] / "controleval" / "data" / "tuning"
    for family, tasks in build_tasks(0).items():
        assert (data / f"{family}_data.json").read_text() == dumps_tasks(tasks), family


def test_eval_run_tuning_with_simc_end_to_end(tmp_path: Path) -> None:
    rows = eval_rows(tmp_path / "run", "--tasks", "tuning", "--method", "simc", "--limit", "1")
    assert sorted(r["type"] for r in rows) == sorted(FAMILIES)
    assert all(r["success"] and r["method"] == "simc" for r in rows)  # the specs are SIMC's own, met by construction
    assert "tau_c" in rows[0]["parameters"]


def test_training_task_set_adds_the_tuning_families_on_request() -> None:
    from controlagent.finetune.data import training_task_set

    tasks = training_task_set(1000, n=1, types=["fopdt", "first_order_stable_fast"], limit=1, tuning=1)
    assert len(tasks["fopdt"]) == 1 and "lag_chain" not in tasks
    assert "fopdt" not in training_task_set(1000, n=1, types=["first_order_stable_fast"], limit=1)


def test_simc_method_reports_no_design_outside_its_rules() -> None:
    from controleval.methods import RunConfig, Solver
    from controleval.runner import load_task_set

    task = load_task_set("engineering").tasks["unstable"][0]
    row = Solver(RunConfig("simc")).solve(task, 0)
    assert not row.success and "unstable pole" in row.reason and row.iterations == 1


def test_simc_rules_have_one_implementation_shared_with_the_expert() -> None:
    from controlagent.agents import classic

    assert simc.reduce is classic.reduce and simc.rules is classic.rules and simc.knobs is classic.knobs


def _expert(task):
    """The expert through the real loop on a task, checked again from scratch."""
    from controlagent.agents.loop import LoopOptions, run_design
    from controlagent.agents.proposers import RuleProposer

    result = run_design(task.plant, task.requirements, RuleProposer("expert"), options=LoopOptions())
    if result.success:
        perf = measure(task.plant, loop_shaping(task.plant, *result.best.parameter))
        assert assess(perf, task.requirements).success
    return result


def test_the_expert_meets_every_shipped_tuning_task() -> None:
    """Every task has a design in the family (SIMC's), and the expert finds one within its budget."""
    missed = [(family, t.id, r.reason) for family, tasks in load_suite().items() for t in tasks
              if not (r := _expert(t)).success]
    assert missed == []


def test_the_expert_meets_held_out_draws_of_the_families_it_missed() -> None:
    """Fresh draws (seed 1) of the families the bandwidth search alone missed: the family search reaches them."""
    drawn = generate(1, families=("sopdt", "nmp_chain", "lag_resonance"))
    missed = [(family, t.id, r.reason) for family, tasks in drawn.items() for t in tasks if not (r := _expert(t)).success]
    assert missed == []
