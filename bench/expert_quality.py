"""How well the rule-based expert engineer designs on generated ControlEval tasks.

For each seed it generates the nine parametric task types, runs the expert's
propose -> loop_shaping -> evaluate -> assess iteration up to the paper's budget per
agent, and prints per type: success rate, mean iterations of successful runs, and how
often a successful design also meets the task's gain-margin minimum. ``--higher-order``
adds the 50 curated higher-order tasks (``controleval/data/higher_order_data.json``).

The expert runs in the paper protocol, without Python's design table
(``LoopOptions(protocol="paper")``: the expert's own ``propose`` answers); ``--table`` runs
it through the table instead (its pick row, the same design).

Run: ``python bench/expert_quality.py [--seeds 0 1 2] [--higher-order] [--types
first_order_unstable ...] [--show-failures] [--write DIR]``. ``--write`` saves the first
seed's tasks with the knobs of each successful design as its witness.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path
from typing import Sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controlagent.agents.loop import LoopOptions, run_design  # noqa: E402
from controlagent.agents.proposers import RuleProposer  # noqa: E402
from controlagent.agents.memory import Attempt  # noqa: E402
from controlagent.control.plant import Plant  # noqa: E402
from controlagent.control.requirements import Requirements  # noqa: E402
from controleval.generate import generate  # noqa: E402
from controleval.tasks import Task, load_task_file, save_tasks  # noqa: E402


HIGHER_ORDER = Path(__file__).resolve().parents[1] / "controleval" / "data" / "higher_order_data.json"


def run_expert(task: Task | tuple[Plant, Requirements], budget: int | None = None,
               gain_margin: bool = False, table: bool = False) -> tuple[bool, int, list[Attempt]]:
    """Run the expert through the agent loop until the requirements hold or the budget
    (the agent's own when None) is spent. A :class:`Task` is judged on its main
    requirements, plus its gain-margin minimum when ``gain_margin`` is set. Without
    ``table`` this is the paper protocol (no design table in the loop)."""
    if isinstance(task, Task):
        plant = task.plant
        req = task.requirements_with_gain_margin() if gain_margin else task.requirements
    else:
        plant, req = task
    result = run_design(plant, req, RuleProposer("expert"), options=LoopOptions(max_iter=budget, protocol="assisted" if table else "paper"))
    return result.success, result.iterations, result.attempts


def _show_failure(seed: int, task: Task, attempts: list[Attempt]) -> None:
    print(f"FAIL seed {seed} {task.type} id {task.id}: {task.plant}; {task.requirements.describe()}")
    for a in attempts[-3:]:
        p = a.performance
        desc = "invalid" if p is None else f"stable={p.stable} PM={p.phase_margin:.2f} Ts={p.settling_time}"
        print(f"    {a.parameter} -> {desc}")


def _row(name: str, runs: Sequence[tuple[Task, bool, int, list[Attempt]]]) -> str:
    ok = [r for r in runs if r[1]]
    iters = statistics.mean(r[2] for r in ok) if ok else float("nan")
    gm = [r for r in ok if r[3][-1].performance.gain_margin >= (r[0].gain_margin_min or 0.0)]
    return (f"{name:30s} {len(ok) / len(runs) * 100:6.1f}% {iters:6.2f} "
            f"{len(gm) / len(runs) * 100:7.1f}% {len(runs):5d}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--types", nargs="*", default=None)
    ap.add_argument("--n", type=int, default=50, help="tasks per type")
    ap.add_argument("--show-failures", action="store_true")
    ap.add_argument("--gain-margin", action="store_true", help="also require each task's gain_margin_min")
    ap.add_argument("--higher-order", action="store_true", help="also run the 50 curated higher-order tasks")
    ap.add_argument("--table", action="store_true", help="run through the design table (default: paper protocol)")
    ap.add_argument("--write", default=None, help="save the first seed's tasks with witnesses here")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    per_type: dict[str, list[tuple[Task, bool, int, list[Attempt]]]] = {}
    first_seed_tasks: dict[str, list[Task]] = {}
    for seed in args.seeds:
        tasks = generate(seed, args.n)
        if args.higher_order and seed == args.seeds[-1]:
            tasks["higher_order"] = load_task_file(HIGHER_ORDER, "higher_order")
        for ttype, items in tasks.items():
            if args.types and ttype not in args.types:
                continue
            done = []
            for t in items:
                ok, k, att = run_expert(t, gain_margin=args.gain_margin, table=args.table)
                per_type.setdefault(ttype, []).append((t, ok, k, att))
                done.append(dataclasses.replace(t, witness=tuple(att[-1].parameter)) if ok else t)
                if not ok and args.show_failures:
                    _show_failure(seed, t, att)
            if seed == args.seeds[0]:
                first_seed_tasks[ttype] = done
    wall = time.perf_counter() - start
    print(f"{'type':30s} {'success':>7s} {'iters':>6s} {'+GM ok':>8s} {'tasks':>5s}")
    for ttype, runs in per_type.items():
        print(_row(ttype, runs))
    every = [r for runs in per_type.values() for r in runs]
    print(_row("overall", every))
    extra = " + curated higher-order" if args.higher_order else ""
    print(f"seeds {args.seeds}{extra}, {'table' if args.table else 'paper protocol (no table)'}, "
          f"{len(every)} runs, wall {wall:.1f} s")
    if args.write:
        for path in save_tasks(first_seed_tasks, args.write):
            print(path)


if __name__ == "__main__":
    main()
