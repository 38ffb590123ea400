"""Batched decoding: several slots' answers decoded together give each slot's solo answer."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import pytest
from llm_fixtures import DESIGN_MESSAGES, DESIGN_SCHEMA, RAMBLING_MESSAGES, SMOLLM2, needs_llama_cpp

from controlagent.llm.errors import BackendError
from controleval.generate import generate
from controleval.methods import RunConfig
from controleval.runner import RunError, read_manifest, read_results, run, trace_path
from controleval.tasks import save_tasks

SEEDS = (3, 17, 40)


def _batched(backends: list[Any], calls: list[dict[str, Any]]) -> list[Any]:
    """Each backend's call on its own slot, all at once from threads."""
    out: list[Any] = [None] * len(calls)

    def go(i: int) -> None:
        out[i] = backends[i].chat(**calls[i])

    threads = [threading.Thread(target=go, args=(i,)) for i in range(len(calls))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


@pytest.mark.llm
def test_answers_decoded_together_are_the_solo_answers(local_backend: Any) -> None:
    from controlagent.llm.llamacpp import LlamaCppBackend

    calls = [{"messages": DESIGN_MESSAGES, "schema": DESIGN_SCHEMA, "seed": s, "temperature": 0.9} for s in SEEDS]
    calls.append({"messages": RAMBLING_MESSAGES, "seed": 5, "temperature": 0.0, "max_tokens": 40})
    solo = [local_backend.chat(**c) for c in calls]
    backends = [LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter="none") for _ in calls]
    try:
        for slot, b in enumerate(backends):
            b.use_slot(slot, len(backends))
        together = _batched(backends, calls)
        again = _batched(backends, calls)  # the same prompts again: each slot reuses its cached prefix
    finally:
        for b in backends:
            b.use_slot(None)
    assert len({r.text for r in solo[:3]}) > 1  # the seeds do sample different answers
    assert [r.text for r in together] == [r.text for r in solo] == [r.text for r in again]
    assert [r.completion_tokens for r in together] == [r.completion_tokens for r in solo]
    assert solo[-1].finish_reason == together[-1].finish_reason == "length"
    assert all(r.cached_tokens == r.prompt_tokens - 1 for r in again)


@pytest.mark.llm
def test_an_answer_does_not_depend_on_the_thread_count(llm_dirs: Path) -> None:
    needs_llama_cpp()
    from controlagent.llm.llamacpp import LlamaCppBackend

    texts = []
    for threads in (1, 2):
        backend = LlamaCppBackend(SMOLLM2, n_ctx=1024, adapter="none", n_threads=threads)
        texts.append(backend.chat(DESIGN_MESSAGES, schema=DESIGN_SCHEMA, seed=11, temperature=0.9).text)
        backend.close()
    assert texts[0] == texts[1]


@pytest.mark.llm
def test_a_stopped_batch_fails_its_calls_and_a_slot_is_used_once(local_backend: Any) -> None:
    from controlagent.llm.llamacpp import LlamaCppBackend

    backend = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter="none")
    backend.use_slot(0, 2)
    try:
        backend.abort("the run was stopped")
        with pytest.raises(BackendError, match="the run was stopped"):
            backend.chat(DESIGN_MESSAGES, schema=DESIGN_SCHEMA, seed=1)
        backend.use_slot(0, 2)  # usable again
        assert backend.chat(RAMBLING_MESSAGES, seed=1, max_tokens=4).completion_tokens == 4
        with pytest.raises(ValueError, match="slot must be within"):
            backend.use_slot(2, 2)
    finally:
        backend.use_slot(None)
    assert local_backend.chat(RAMBLING_MESSAGES, seed=1, max_tokens=4).completion_tokens == 4


def _rows(out: Path) -> dict[Any, tuple[Any, ...]]:
    return {k: (r.success, r.iterations, r.controller, r.reason) for k, r in read_results(out).items()}


@pytest.mark.llm
def test_a_batched_run_writes_the_rows_of_a_run_one_at_a_time(llm_dirs: Path, tmp_path: Path) -> None:
    needs_llama_cpp()
    save_tasks(generate(0, n=2), tmp_path / "tasks")
    from controleval.runner import load_task_set

    tasks = load_task_set(str(tmp_path / "tasks"))
    config = RunConfig("controlagent", protocol="paper", compact=True, max_iter=3)
    types = ["first_order_stable_fast", "second_order_stable_moderate", "first_order_unstable"]
    run(tasks, config, tmp_path / "one", types=types, batch=1, progress=None)
    run(tasks, config, tmp_path / "many", types=types, progress=None)  # the default batches here
    assert read_manifest(tmp_path / "one")["commands"][-1]["batch"] == 1
    assert read_manifest(tmp_path / "many")["commands"][-1]["batch"] == 8
    assert _rows(tmp_path / "many") == _rows(tmp_path / "one") and len(_rows(tmp_path / "one")) == 6
    for key in read_results(tmp_path / "many"):
        records = [json.loads(line) for line in trace_path(tmp_path / "many", key).read_text().splitlines()]
        assert records[0]["kind"] == "task" and records[-1]["kind"] == "final"
    again = run(tasks, config, tmp_path / "many", types=types, progress=None)
    assert (again.done, again.skipped) == (0, 6)


def test_batch_is_refused_where_it_cannot_run(tmp_path: Path) -> None:
    tasks = {"first_order_stable_fast": generate(0, n=1)["first_order_stable_fast"]}
    with pytest.raises(RunError, match="needs a language model in this process"):
        run(tasks, RunConfig("expert"), tmp_path / "a", batch=2, progress=None)
    with pytest.raises(RunError, match="do not go together"):
        run(tasks, RunConfig("controlagent"), tmp_path / "b", batch=2, workers=2, progress=None)
    with pytest.raises(RunError, match="--batch must be within"):
        run(tasks, RunConfig("controlagent"), tmp_path / "c", batch=0, progress=None)
    summary = run(tasks, RunConfig("expert"), tmp_path / "d", progress=None)  # no model: one at a time
    assert summary.done == 1 and read_manifest(tmp_path / "d")["commands"][-1]["batch"] == 1


class _FakeBackend:
    name = "fake"

    def __init__(self) -> None:
        self.slots: list[Any] = []
        self.aborted: list[str] = []

    def use_slot(self, slot: Any, n: int = 1) -> None:
        self.slots.append(slot)

    def abort(self, why: str) -> None:
        self.aborted.append(why)


class _FakeSolver:
    """Solves by waiting until released; the task with id 1 fails."""

    made: list["_FakeSolver"] = []
    release = threading.Event()

    def __init__(self, config: RunConfig) -> None:
        self.proposer = type("P", (), {"chat_backend": _FakeBackend(), "backend": "fake"})()
        self.closed = False
        _FakeSolver.made.append(self)

    def solve(self, task: Any, trial: int, trace: Path) -> Any:
        if task.id == 1:
            raise BackendError("llama.cpp failed")
        _FakeSolver.release.wait(5)
        return task.id

    def close(self) -> None:
        self.closed = True


def test_a_failing_loop_stops_the_others_and_closes_every_solver(monkeypatch: pytest.MonkeyPatch) -> None:
    import controleval.batched as batched

    monkeypatch.setattr(batched, "Solver", _FakeSolver)
    tasks = generate(0, n=4)["first_order_stable_fast"]
    got: list[Any] = []
    with pytest.raises(BackendError, match="llama.cpp failed"):
        batched.solve_batched([(t, 0) for t in tasks], RunConfig("controlagent"), 3, lambda t, k: Path("x"),
                              got.append)
    _FakeSolver.release.set()
    solvers = _FakeSolver.made
    assert len(solvers) == 3 and all(s.closed for s in solvers)
    assert all(s.proposer.chat_backend.aborted == ["the run was stopped"] for s in solvers)
    assert sorted(s.proposer.chat_backend.slots[0] for s in solvers) == [0, 1, 2]
    assert all(s.proposer.chat_backend.slots[-1] is None for s in solvers)


@pytest.mark.llm
def test_finetune_collect_batches_on_the_embedded_model(llm_dirs: Path, tmp_path: Path) -> None:
    needs_llama_cpp()
    from typer.testing import CliRunner

    from controlagent.cli.app import app

    res = CliRunner().invoke(app, ["finetune", "collect", "--seeds", "1240", "--out", str(tmp_path), "--protocol",
                                   "paper", "--types", "first_order_stable_fast", "--limit", "2", "--batch", "2",
                                   "--quiet"])
    assert res.exit_code == 0, res.output
    run_dir = tmp_path / "seed-1240"
    assert read_manifest(run_dir)["commands"][-1]["batch"] == 2 and len(read_results(run_dir)) == 2
