"""Wall time of ControlEval passes on this machine, and the scores they produce.

1. a full ``expert`` pass over every available task (500 with the shipped data, else the
   450 generated ones), with one worker and with ``--workers`` workers;
2. a full ``pidtune`` pass, printed per type next to the paper's PIDtune row;
3. a ``controlagent`` run with the embedded model on a few tasks: seconds per task and
   per iteration.

Every pass goes through :func:`controleval.runner.run` into a temporary run directory,
exactly as ``controlagent eval run`` does, so the times include traces and fsyncs.

Run: ``python bench/eval_speed.py [--tasks builtin|DIR] [--workers 2] [--llm-tasks 3]
[--llm-max-iter 2] [--skip-llm]``. It writes nothing outside a temporary folder.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controleval import metrics  # noqa: E402
from controleval.methods import RunConfig  # noqa: E402
from controleval.runner import load_task_set, read_results, run  # noqa: E402
from controleval.tasks import TASK_TYPES  # noqa: E402


def _pass(task_set, config: RunConfig, out: Path, **kw) -> tuple[float, list]:
    start = time.perf_counter()
    run(task_set, config, out, progress=None, **kw)
    return time.perf_counter() - start, list(read_results(out).values())


def _table(title: str, rows: list, paper: tuple[float, ...] | None = None,
           paper_gm: tuple[float, ...] | None = None) -> None:
    main, gm = metrics.by_type(rows), metrics.by_type(rows, "success_gm")
    print(f"\n{title}")
    print(f"{'type':30s} {'tasks':>5s} {'ASR%':>6s} {'+GM%':>6s} {'iters':>6s}" + ("  paper  +GM" if paper else ""))
    for t in [t for t in TASK_TYPES if t in main] + [metrics.OVERALL]:
        s = main[t]
        it = f"{s.mean_iterations:6.2f}" if s.mean_iterations is not None else "     -"
        line = f"{t:30s} {s.tasks:5d} {s.asr:6.1f} {gm[t].asr:6.1f} {it}"
        if paper and t in TASK_TYPES:
            i = TASK_TYPES.index(t)
            line += f"  {paper[i]:5.1f} {paper_gm[i]:5.1f}"
        print(line)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="builtin")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--llm-tasks", type=int, default=3, help="tasks for the embedded-model run")
    ap.add_argument("--llm-max-iter", type=int, default=2)
    ap.add_argument("--skip-llm", action="store_true")
    args = ap.parse_args(argv)
    task_set = load_task_set(args.tasks)
    if task_set.note:
        print(f"note: {task_set.note}")
    n = sum(len(v) for v in task_set.tasks.values())
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        one, rows = _pass(task_set, RunConfig("expert"), root / "expert-1")
        many, rows_w = _pass(task_set, RunConfig("expert"), root / f"expert-{args.workers}", workers=args.workers)
        same = {r.key: (r.success, r.controller) for r in rows} == {r.key: (r.success, r.controller) for r in rows_w}
        print(f"expert pass, {n} tasks: {one:.2f} s with 1 worker ({one / n * 1000:.1f} ms/task), "
              f"{many:.2f} s with {args.workers} workers; identical rows: {same}")
        _table("expert per type", rows)
        pid_s, pid_rows = _pass(task_set, RunConfig("pidtune"), root / "pidtune")
        print(f"\npidtune pass, {n} tasks: {pid_s:.2f} s")
        _table("pidtune per type (ours vs the paper's PIDtune)", pid_rows, metrics.PAPER_ASR["PIDtune"],
               metrics.PAPER_ASR_GM["PIDtune"])
        if args.skip_llm:
            return
        types = list(task_set.tasks)[: args.llm_tasks]
        llm_s, llm_rows = _pass(task_set, RunConfig("controlagent", max_iter=args.llm_max_iter),
                                root / "controlagent", types=types, limit=1)
        iters = sum(r.iterations for r in llm_rows)
        tokens = sum(r.tokens["prompt"] + r.tokens["completion"] for r in llm_rows)
        print(f"\ncontrolagent with the embedded model, {len(llm_rows)} task(s), budget {args.llm_max_iter}: "
              f"{llm_s:.1f} s wall incl. model load, {sum(r.seconds for r in llm_rows) / len(llm_rows):.1f} s/task, "
              f"{sum(r.seconds for r in llm_rows) / iters:.1f} s/iteration, {tokens / len(llm_rows):.0f} tokens/task, "
              f"{sum(r.success for r in llm_rows)} solved")


if __name__ == "__main__":
    main()
