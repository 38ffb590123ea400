"""bench/early_stop.py replays the loop's own Stall on traces: a success after the stop counts as lost."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from controlagent.agents.loop import MAX_RESAMPLES
from controlagent.outputs.trace_file import TRACE_VERSION

_BENCH = importlib.util.spec_from_file_location("early_stop", Path(__file__).parents[1] / "bench" / "early_stop.py")
early_stop = importlib.util.module_from_spec(_BENCH)
_BENCH.loader.exec_module(early_stop)

REQ = {"phase_margin_min": 45.0, "settling_time_min": 1.0, "settling_time_max": 2.0}


def _trace(path: Path, exhausted: int, solved_at: int | None) -> Path:
    """A trace whose first ``exhausted`` iterations are each resampled to the limit, all at one design."""
    records = [{"kind": "task", "requirements": REQ}]
    n = (solved_at or exhausted + 2)
    for k in range(1, n + 1):
        if k <= exhausted:
            records += [{"kind": "resample", "iteration": k}] * MAX_RESAMPLES
        ok = k == solved_at
        metrics = {"stable": True, "settling_time": 1.5 if ok else 5.0, "phase_margin": 60.0}
        records.append({"kind": "iteration", "iteration": k, "parameter": [1.0, 3.0], "metrics": metrics,
                        "success": ok})
    path.write_text("".join(json.dumps({"trace_version": TRACE_VERSION, **r}) + "\n" for r in records))
    return path


@pytest.mark.parametrize("refused, lost", [(3, True), (4, False)])
def test_a_success_after_three_refused_iterations_is_lost_only_when_the_limit_is_three(tmp_path, refused, lost):
    # the first design is the first best (progress), so iterations 2-4 are the three refused in a row
    trace = _trace(tmp_path / "t.jsonl", exhausted=4, solved_at=5)
    as_run, solved, calls, kept = early_stop.replay(trace, patience=0, refused=refused)
    assert as_run and solved is not lost
    assert calls == 4 * (1 + MAX_RESAMPLES) + 1
    assert kept == (calls - 1 if lost else calls)


def test_patience_stops_a_loop_that_never_improves(tmp_path):
    trace = _trace(tmp_path / "t.jsonl", exhausted=0, solved_at=None)
    as_run, solved, calls, kept = early_stop.replay(trace, patience=1, refused=0)
    # the first design sets the best, the second does not improve it: the stop comes after two designs
    assert (as_run, solved, calls, kept) == (False, False, 2, 2)


def test_the_command_reports_each_setting(tmp_path, capsys):
    run = tmp_path / "run"
    (run / "traces").mkdir(parents=True)
    _trace(run / "traces" / "a.jsonl", exhausted=4, solved_at=5)
    early_stop.main([str(run), "--patience", "6", "--refused", "3,4"])
    out = capsys.readouterr().out
    assert "REFUSED 3: solved 0 (as run 1, lost 1)" in out and "REFUSED 4: solved 1 (as run 1, lost 0)" in out
