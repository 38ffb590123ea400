"""Several tasks' design loops at once on the embedded model, their answers decoded together.

The design loop is sequential per task; with ``batch`` > 1 the runner runs that many
loops side by side, each in a thread with a :class:`~controleval.methods.Solver` of its
own whose backend owns one slot of the model's batch decoder
(:mod:`controlagent.llm.batch`). While one loop's Python measures a design, the
others' answers keep decoding, and every decode step carries one token of each
answer in flight. The rows are those of a one-at-a-time run but for the last bits of
the logits (``docs/controleval.md`` says what varies, measured); the runner's results
file, resume and trace handling are unchanged.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from controlagent.agents.proposers import proposer_kind
from controlagent.llm.runtime import free_cores
from controleval.methods import Row, RunConfig, Solver, get_method
from controleval.tasks import Task

#: Loops run together when ``--batch`` is not given, on the embedded model with one worker (docs/controleval.md).
DEFAULT_BATCH = 8
#: Most loops one batched run may hold.
MAX_BATCH = 32


def batches(config: RunConfig) -> bool:
    """Whether ``config`` runs a language model in this process, whose calls a batch can share."""
    method = get_method(config.method)
    return method.llm and method.kind != "pidtune" and proposer_kind(config.backend).local


def batch_size(config: RunConfig, batch: int | None, workers: int) -> int:
    """The loops run together: ``batch`` when given, else :data:`DEFAULT_BATCH` where it pays, else 1.

    It pays on the embedded model with one worker (worker processes each decode on their own).
    A ``batch`` out of range, beside workers or without a model in this process is a ValueError.
    """
    if batch is None:
        return DEFAULT_BATCH if workers == 1 and batches(config) else 1
    if not 1 <= batch <= MAX_BATCH:
        raise ValueError(f"--batch must be within [1, {MAX_BATCH}], got {batch}")
    if batch > 1 and workers > 1:
        raise ValueError("--batch and --workers do not go together: one process decodes the batch")
    if batch > 1 and not batches(config):
        raise ValueError(f"--batch needs a language model in this process (the llamacpp backend); method "
                         f"{config.method!r} with backend {config.backend or 'from the config'} has none")
    return batch


def _slot_backend(solver: Solver) -> Any:
    backend = getattr(solver.proposer, "chat_backend", None)
    if backend is None or not hasattr(backend, "use_slot"):
        raise ValueError(f"method {solver.method.name!r} with backend {solver.proposer.backend!r} has no batch decoder")
    return backend


def solve_batched(todo: Sequence[tuple[Task, int]], config: RunConfig, n: int,
                  trace_for: Callable[[Task, int], Path], record: Callable[[Row], None]) -> None:
    """Solve ``todo`` with ``n`` loops at once; each row goes to ``record`` (in this thread) as it is done.

    A failure in one loop, or Ctrl-C here, stops the others at their next model call; the
    rows recorded until then stay, so the run resumes from them.
    """
    n = max(1, min(n, len(todo)))
    jobs: queue.SimpleQueue[tuple[Task, int]] = queue.SimpleQueue()
    for job in todo:
        jobs.put(job)
    done: queue.SimpleQueue[tuple[Row | None, BaseException | None]] = queue.SimpleQueue()
    stop = threading.Event()
    # One thread count for all: backends that differed in it would be different loads of the model.
    config = dataclasses.replace(config, n_threads=config.n_threads or free_cores())
    solvers = [Solver(config) for _ in range(n)]
    backends = [_slot_backend(s) for s in solvers]
    for slot, backend in enumerate(backends):
        backend.use_slot(slot, n)

    def loop(solver: Solver) -> None:
        try:
            while not stop.is_set():
                try:
                    task, trial = jobs.get_nowait()
                except queue.Empty:
                    return
                done.put((solver.solve(task, trial, trace_for(task, trial)), None))
        except BaseException as exc:  # noqa: BLE001 - handed to the runner's thread, which raises it
            done.put((None, exc))

    threads = [threading.Thread(target=loop, args=(s,), daemon=True, name=f"design-{i}")
               for i, s in enumerate(solvers)]
    for t in threads:
        t.start()
    try:
        for _ in range(len(todo)):
            while True:
                try:
                    row, error = done.get(timeout=0.5)
                    break
                except queue.Empty:
                    if not any(t.is_alive() for t in threads) and done.empty():
                        return
            if error is not None:
                raise error
            assert row is not None
            record(row)
    finally:
        if any(t.is_alive() for t in threads):
            stop.set()
            for backend in backends:
                backend.abort("the run was stopped")
        for t in threads:
            t.join()
        for backend in backends:
            backend.use_slot(None)
        for s in solvers:
            s.close()
