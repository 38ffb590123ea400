"""One at a time against batched: the same ControlEval tasks run both ways in one invocation.

Runs ``controlagent eval run --method controlagent --protocol paper --limit 5`` (the
builtin set's first five tasks of each type, the shipped paper adapter, one trial) twice
through :func:`controleval.runner.run`, each into a temporary run directory: first with
``batch=N`` (N loops decoded together), then with ``batch=1`` (one design loop at a
time). It prints each pass's wall time, successes, design iterations, generated
tokens per second and the load average around it, the ratio of the wall times, and
whether the rows agree (success, iterations, controller) task by task.

Run: ``python bench/batch_speed.py [--limit 5] [--batch 8] [--types T1,T2] [--max-iter K]
[--threads N]``. It writes nothing outside a temporary folder. The ratio is what to
read on a shared machine: both passes see about the same load.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controleval.methods import RunConfig  # noqa: E402
from controleval.runner import load_task_set, read_results, run  # noqa: E402


def _load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def _pass(config: RunConfig, out: Path, batch: int, args: argparse.Namespace) -> dict:
    before = _load()
    start = time.perf_counter()
    run(load_task_set("builtin"), config, out, limit=args.limit, types=args.types, batch=batch, progress=None)
    wall = time.perf_counter() - start
    rows = read_results(out)
    generated = sum(r.tokens.get("completion", 0) for r in rows.values())
    return {"wall": wall, "rows": rows, "ok": sum(r.success for r in rows.values()),
            "iterations": sum(r.iterations for r in rows.values()), "generated": generated,
            "load": f"{before} -> {_load()}"}


def _show(label: str, p: dict) -> None:
    print(f"{label:15s} {p['wall']:8.1f} s  ok {p['ok']}/{len(p['rows'])}  iterations {p['iterations']}  "
          f"{p['generated'] / p['wall']:6.1f} generated tokens/s  load {p['load']}", flush=True)


def _same(a, b) -> bool:
    return (a.success, a.iterations, a.controller) == (b.success, b.iterations, b.controller)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=5)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--types", type=lambda s: s.split(","), default=None)
    ap.add_argument("--max-iter", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None, help="llama.cpp threads (default: the free cores)")
    args = ap.parse_args(argv)
    config = RunConfig("controlagent", protocol="paper", compact=True, max_iter=args.max_iter,
                       n_threads=args.threads)
    with tempfile.TemporaryDirectory() as tmp:  # batched first: on a busy machine its figure comes out first
        many = _pass(config, Path(tmp) / "batched", args.batch, args)
        _show(f"batched x{args.batch}", many)
        one = _pass(config, Path(tmp) / "one", 1, args)
        _show("one at a time", one)
    n = len(one["rows"])
    print(f"ratio (one at a time / batched): wall {one['wall'] / many['wall']:.2f}x, "
          f"tokens/s {(many['generated'] / many['wall']) / (one['generated'] / one['wall']):.2f}x")
    differ = sorted(k for k in one["rows"] if k not in many["rows"] or not _same(one["rows"][k], many["rows"][k]))
    print(f"rows that agree (success, iterations, controller): {n - len(differ)} of {n}"
          + (f"; differ: {', '.join(f'{t}/{i}' for t, i, _ in differ)}" if differ else ""))


if __name__ == "__main__":
    main()
