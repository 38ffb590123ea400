"""The engineering suite: classic plants with witnesses, run and reported per family."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from run_helpers import eval_rows

from controlagent.control.evaluator import measure
from controlagent.control.loopshape import loop_shaping
from controlagent.control.requirements import assess
from controleval.engineering import CURATED, FAMILIES, build_tasks, load_suite, training_tasks
from controleval.runner import load_task_set
from controleval.tasks import dumps_tasks, task_key


def test_every_suite_task_is_proven_feasible_by_its_witness() -> None:
    suite = load_suite()
    assert tuple(suite) == FAMILIES
    assert all(len(tasks) == 5 for tasks in suite.values())
    for tasks in suite.values():
        for t in tasks:
            perf = measure(t.plant, loop_shaping(t.plant, *t.witness))
            assert assess(perf, t.requirements).success, t.metadata


def test_suite_covers_the_families_it_names() -> None:
    suite = load_suite()
    assert all(any(abs(p) < 1e-12 for p in t.plant.poles) for t in suite["integrator"])
    assert all(sum(abs(p) < 1e-12 for p in t.plant.poles) == 2 for t in suite["double_integrator"])
    assert all(not t.plant.is_stable for t in suite["unstable"])
    assert all(any(z.real > 0 for z in t.plant.zeros) for t in suite["nonminimum_phase"])
    assert all(t.plant.delay > 0 for f in ("delay_lag", "delay_two_lags") for t in suite[f])
    assert all(min(abs(p.real) / abs(p) for p in t.plant.poles if abs(p.imag) > 0) < 0.16 for t in suite["resonance"])
    windows = [t.requirements.settling_time_max for t in suite["time_scale"]]
    assert min(windows) <= 0.01 and max(windows) >= 3600  # milliseconds to hours


def test_suite_plants_are_none_of_the_controleval_sets() -> None:
    builtin = {task_key(t) for ts in load_task_set("builtin").tasks.values() for t in ts}
    assert not builtin & {task_key(t) for ts in load_suite().values() for t in ts}


@pytest.mark.slow  # the witness searches: about a minute
def test_shipped_suite_is_what_build_tasks_writes() -> None:
    fresh = build_tasks(0)
    data = Path(__file__).parents[1] / "controleval" / "data" / "engineering"
    for family, tasks in fresh.items():
        assert (data / f"{family}_data.json").read_text() == dumps_tasks(tasks), family
    assert sum(map(len, fresh.values())) == sum(map(len, CURATED.values()))


def test_training_tasks_are_feasible_seeded_and_never_the_suite() -> None:
    with pytest.raises(ValueError, match="training seeds"):
        training_tasks(0, 1)
    a = training_tasks(1000, 2, ("delay_lag", "nonminimum_phase"))
    assert a == training_tasks(1000, 2, ("delay_lag", "nonminimum_phase"))
    held = {task_key(t) for ts in load_suite().values() for t in ts}
    for tasks in a.values():
        assert len(tasks) == 2
        for t in tasks:
            assert task_key(t) not in held
            assert assess(measure(t.plant, loop_shaping(t.plant, *t.witness)), t.requirements).success


def test_training_families_span_time_scales() -> None:
    tasks = training_tasks(1001, 12, ("integrator",))["integrator"]
    ts = [t.requirements.settling_time_max for t in tasks]
    assert max(ts) / min(ts) > 100


def test_eval_run_on_the_suite_reports_per_family(tmp_path: Path) -> None:
    out = tmp_path / "eng"
    rows = eval_rows(out, "--tasks", "engineering", "--method", "expert", "--limit", "1")
    assert sorted(r["type"] for r in rows) == sorted(FAMILIES)
    assert json.loads((out / "manifest.json").read_text())["tasks"]["source"] == "builtin:engineering"
    from typer.testing import CliRunner

    from controlagent.cli.app import app

    res = CliRunner().invoke(app, ["eval", "report", str(out)])
    assert res.exit_code == 0, res.output
    text = (out / "report.md").read_text()
    assert "| double int |" in text.replace(" | ", " |\n| ") and "RHP zero" in text
    assert "paper: ControlAgent" not in text and "engineering suite" in text
    per_iteration = next(line for line in text.splitlines() if " s/iteration |" in line)
    seconds = sum(r["seconds"] for r in rows) / sum(r["iterations"] for r in rows)
    assert per_iteration.rstrip(" |").endswith(f"{seconds:.3f}")  # the overall column
