"""The resumable runner: kill -9 and resume, torn tails, manifests, locks, workers, re-verification."""

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from run_helpers import generated_tasks

from controlagent.control.evaluator import measure
from controlagent.control.loopshape import Controller
from controlagent.control.requirements import assess
from controleval.methods import Row, RunConfig
from controleval.runner import (LOCK, RESULTS, ResultsFile, RunError, load_task_set, read_manifest, read_results,
                                run, select_tasks, trace_path)

TYPES = ["first_order_unstable", "second_order_unstable", "second_order_stable_fast"]
TRIALS = 2
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def task_dir(tmp_path_factory):
    return generated_tasks(tmp_path_factory.mktemp("tasks"), 20)


@pytest.fixture(scope="module")
def reference(task_dir, tmp_path_factory):
    """An uninterrupted expert run of the same selection, in-process."""
    out = tmp_path_factory.mktemp("reference") / "run"
    run(load_task_set(str(task_dir)), RunConfig("expert"), out, trials=TRIALS, types=TYPES, progress=None)
    return out


def command(task_dir, out, workers=1):
    return [sys.executable, "-m", "controleval.cli", "run", "--tasks", str(task_dir), "--method", "expert",
            "--types", ",".join(TYPES), "--trials", str(TRIALS), "--out", str(out), "--workers", str(workers),
            "--quiet"]


def children(pid):
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def alive(pid):
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def content(row: Row):
    return (row.success, row.success_gm, row.iterations, row.parameters, row.controller)


@pytest.mark.parametrize("workers", [1, 2])
def test_kill_9_mid_run_then_rerun_equals_an_uninterrupted_run(task_dir, reference, tmp_path, workers):
    out = tmp_path / "killed"
    results = out / RESULTS
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = command(task_dir, out, workers)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        if results.exists() and results.read_bytes().count(b"\n") >= 1:
            break
        time.sleep(0.002)
    orphans = children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert len(orphans) >= workers - 1
    until = time.monotonic() + 10
    while any(alive(p) for p in orphans) and time.monotonic() < until:
        time.sleep(0.05)
    assert not any(alive(p) for p in orphans), "worker processes outlived the killed runner"
    total = 20 * len(TYPES) * TRIALS
    kept = results.read_bytes().count(b"\n")
    assert 1 <= kept < total, "the run finished before it could be killed; make it longer"
    with results.open("ab") as fh:                     # what a kill in the middle of a write leaves
        fh.write(b'{"type": "first_order_unstable", "id": 7, "tri')
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr
    assert f"{total - kept} row(s) run, {kept} already done, {total} in all" in res.stdout
    lines = results.read_text().splitlines()
    rows = [Row.from_json(json.loads(line)) for line in lines]
    assert len({r.key for r in rows}) == len(rows) == total
    ref = read_results(reference)
    assert {r.key for r in rows} == set(ref)
    assert all(content(r) == content(ref[r.key]) for r in rows)
    assert all(trace_path(out, r.key).is_file() for r in rows)
    assert not list((out / "traces").glob("*.part"))
    assert len(read_manifest(out)["commands"]) == 2


def test_every_success_reverifies_from_scratch(task_dir, reference, tmp_path):
    tasks = {(t.type, t.id): t for ts in load_task_set(str(task_dir)).tasks.values() for t in ts}
    pid = tmp_path / "pid"
    run(load_task_set(str(task_dir)), RunConfig("pidtune"), pid, limit=8, progress=None)
    rows = list(read_results(reference).values()) + list(read_results(pid).values())
    assert sum(r.success for r in rows) > len(rows) // 2
    for r in rows:
        task = tasks[(r.type, r.id)]
        if r.controller is None:
            assert not r.success
            continue
        perf = measure(task.plant, Controller.from_coeffs(r.controller["num"], r.controller["den"]))
        assert assess(perf, task.requirements).success == r.success, r.key
        assert assess(perf, task.requirements_with_gain_margin()).success == r.success_gm, r.key


def test_worker_processes_give_the_same_rows(task_dir, tmp_path):
    tasks = load_task_set(str(task_dir))
    run(tasks, RunConfig("expert"), tmp_path / "one", types=TYPES[:2], limit=4, progress=None)
    run(tasks, RunConfig("expert"), tmp_path / "two", types=TYPES[:2], limit=4, workers=2, progress=None)
    one, two = read_results(tmp_path / "one"), read_results(tmp_path / "two")
    assert set(one) == set(two) and all(content(one[k]) == content(two[k]) for k in one)
    assert all(trace_path(tmp_path / "two", k).is_file() for k in two)


def test_a_run_can_grow_but_not_change(task_dir, tmp_path):
    tasks = load_task_set(str(task_dir))
    out = tmp_path / "run"
    assert run(tasks, RunConfig("pidtune"), out, types=TYPES[:1], limit=2, progress=None).done == 2
    grown = run(tasks, RunConfig("pidtune"), out, types=TYPES[:1], limit=3, trials=2, progress=None)
    assert (grown.skipped, grown.done) == (2, 4)
    with pytest.raises(RunError, match='method: "pidtune" there, "expert" now'):
        run(tasks, RunConfig("expert"), out, progress=None)
    with pytest.raises(RunError, match="seed: 0 there, 5 now"):
        run(tasks, RunConfig("pidtune", seed=5), out, progress=None)
    assert len(read_results(out)) == 6


def test_a_second_runner_on_the_same_directory_is_refused(task_dir, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        with pytest.raises(RunError, match="another eval run"):
            run(load_task_set(str(task_dir)), RunConfig("pidtune"), out, limit=1, progress=None)
    finally:
        os.close(fd)


def test_torn_tail_is_cut_and_a_corrupt_row_is_refused(tmp_path):
    path = tmp_path / RESULTS
    row = Row("first_order_stable_fast", 0, 0, "x", 1, True, True, 1, None, None, None, None, "ok")
    good = json.dumps(row.to_json()) + "\n"
    path.write_text(good + good.replace('"id": 0', '"id": 1') + good[:40])
    f = ResultsFile(path)
    assert set(f.recover()) == {("first_order_stable_fast", 0, 0), ("first_order_stable_fast", 1, 0)}
    assert path.read_text().endswith("\n") and path.read_text().count("\n") == 2
    f.append(Row.from_json({**row.to_json(), "id": 2}))
    f.close()
    assert len(read_results(tmp_path)) == 3
    path.write_text(good + "not json\n" + good)
    with pytest.raises(RunError, match="line 2 is not a result row"):
        read_results(tmp_path)


def test_task_selection_errors_and_builtin_source(task_dir):
    tasks = load_task_set(str(task_dir)).tasks
    with pytest.raises(RunError, match="unknown task type"):
        select_tasks(tasks, ["first_order_fast"])
    with pytest.raises(RunError, match="higher_order are not in this task set"):
        select_tasks(tasks, ["higher_order"])
    picked = select_tasks(tasks, ["first_order_unstable", "first_order_stable_fast"], limit=2)
    assert list(picked) == ["first_order_stable_fast", "first_order_unstable"]
    assert [t.id for t in picked["first_order_unstable"]] == [0, 1]
    builtin = load_task_set("builtin")
    assert builtin.source in ("builtin:data", "builtin:generated-seed-0")
    assert (builtin.note != "") == (builtin.source != "builtin:data")


class FakeSolver:
    """Stands in for a backend-holding solver; remembers which thread built it."""

    made = []

    def __init__(self, config):
        import threading

        self.thread = threading.get_ident()
        FakeSolver.made.append(self)

    def solve(self, task, trial, trace=None):
        if task.id == 99:
            from controlagent.llm.errors import BackendError

            raise BackendError("the server went away")
        return Row(task.type, task.id, trial, "controlagent", task.agent, True, True, 1, None, None, None, None,
                   str(self.thread))

    def close(self):
        self.closed = True


def test_openai_backend_uses_threads_with_one_solver_each(task_dir, tmp_path, monkeypatch):
    import controleval.runner as runner_module

    FakeSolver.made = []
    monkeypatch.setattr(runner_module, "Solver", FakeSolver)
    tasks = load_task_set(str(task_dir)).tasks["first_order_stable_fast"][:6]
    got = []
    runner_module._execute([(t, 0) for t in tasks], RunConfig("controlagent"), tmp_path, 3, "openai", got.append)
    assert sorted(r.id for r in got) == [t.id for t in tasks]
    assert 1 <= len(FakeSolver.made) <= 3 and all(s.closed for s in FakeSolver.made)
    assert {r.reason for r in got} <= {str(s.thread) for s in FakeSolver.made}


def test_a_backend_failure_stops_the_run_keeping_finished_rows(task_dir, tmp_path, monkeypatch):
    import dataclasses

    import controleval.runner as runner_module

    monkeypatch.setattr(runner_module, "Solver", FakeSolver)
    monkeypatch.setattr(runner_module, "describe_backend", lambda config: {"backend": "llamacpp", "model": "m",
                                                                           "adapter": None, "base_url": None,
                                                                           "files": {}})
    tasks = load_task_set(str(task_dir)).tasks["first_order_stable_fast"][:3]
    tasks.append(dataclasses.replace(tasks[0], id=99))
    with pytest.raises(RunError, match=r"the server went away; 3 of 4 row\(s\) are saved"):
        run({"first_order_stable_fast": tasks}, RunConfig("controlagent"), tmp_path / "run", progress=None, batch=1)
    assert len(read_results(tmp_path / "run")) == 3
