"""ASR, AgSR, iterations, budget curves and trace error curves on hand-checked examples."""

import json

import pytest

from controleval import metrics
from controleval.methods import Row


def row(t, i, trial, ok, iters=1, tokens=0, seconds=1.0, gm=None):
    return Row(t, i, trial, "m", 1, ok, ok if gm is None else gm, iters, None, None, None, None, "",
               {"prompt": tokens, "completion": 0}, seconds)


A, B = "first_order_stable_fast", "first_order_unstable"
ROWS = [row(A, 0, 0, True, 2, 100), row(A, 1, 0, False, 10, 300), row(A, 0, 1, True, 3, 100, gm=False),
        row(A, 1, 1, True, 1, 100), row(B, 0, 0, False, 20, 0, 3.0), row(B, 0, 1, False, 20, 0, 3.0)]


def test_asr_agsr_iterations_and_costs():
    table = metrics.by_type(ROWS)
    assert list(table) == [A, B, metrics.OVERALL]
    a = table[A]
    assert (a.tasks, a.trials, a.runs) == (2, 2, 4)
    assert a.asr == pytest.approx(75.0) and a.agsr == pytest.approx(100.0)
    assert a.mean_iterations == pytest.approx(2.0) and a.tokens_per_task == pytest.approx(150.0)
    assert table[B].asr == 0 and table[B].agsr == 0 and table[B].mean_iterations is None
    overall = table[metrics.OVERALL]
    assert overall.asr == pytest.approx(50.0) and overall.agsr == pytest.approx(200 / 3)
    assert overall.seconds_per_task == pytest.approx(10 / 6)
    assert a.seconds_per_iteration == pytest.approx(4 / 16) and table[B].seconds_per_iteration == pytest.approx(6 / 40)
    assert overall.seconds_per_iteration == pytest.approx(10 / 56)
    assert metrics.by_type(ROWS, "success_gm")[A].asr == pytest.approx(50.0)


def test_budget_curves_count_a_success_from_its_iteration_on():
    curves = metrics.budget_curves(ROWS, max_k=3)
    assert curves[A] == pytest.approx([25.0, 50.0, 75.0])
    assert curves[B] == [0.0, 0.0, 0.0]
    assert curves[metrics.OVERALL] == pytest.approx([100 / 6, 100 / 3, 50.0])


def test_paper_rows_match_the_published_overall_means():
    assert metrics.paper_overall(metrics.PAPER_ASR["PIDtune"]) == pytest.approx(68.2)
    assert metrics.paper_overall(metrics.PAPER_ITERATIONS["ControlAgent"]) is None
    assert all(len(v) == 10 for v in metrics.PAPER_ASR.values())


def write_trace(path, task_type, iterations):
    recs = [{"trace_version": 1, "kind": "task", "type": task_type,
             "requirements": {"phase_margin_min": 60.0, "settling_time_min": 1.0, "settling_time_max": 3.0}}]
    for m in iterations:
        recs.append({"trace_version": 1, "kind": "iteration", "metrics": m})
    recs.append({"trace_version": 1, "kind": "final"})
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))


def test_error_curves_average_per_iteration_and_carry_the_last_value(tmp_path):
    (tmp_path / "traces").mkdir()
    write_trace(tmp_path / "traces" / "a.jsonl", A, [{"settling_time": 5.0, "phase_margin": 30.0},
                                                     {"settling_time": 2.0, "phase_margin": "inf"}])
    write_trace(tmp_path / "traces" / "b.jsonl", A, [{"settling_time": None, "phase_margin": 40.0}])
    write_trace(tmp_path / "traces" / "c.jsonl", B, [None, {"settling_time": 0.5, "phase_margin": 61.0}])
    curves = metrics.error_curves(tmp_path)
    assert curves[A]["settling_time_error"] == pytest.approx([100.0, 0.0])
    assert curves[A]["phase_margin_error"] == pytest.approx([(-50 - 100 / 3) / 2, -50 / 3])
    assert curves[B]["settling_time_error"][0] is None and curves[B]["settling_time_error"][1] == pytest.approx(25.0)
