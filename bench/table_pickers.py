"""How much of the success is the design table's, and how much the choice of row.

Runs the design loop on the shipped ControlEval tasks with rule proposers that answer
one row of Python's design table: always the first (lowest omega_L), always the last,
a seeded random row, or the row the expert would take. With iteration (the paper's
budgets) and without (one design per task), it prints ASR per type, so a model's score
can be read against what blind row choices already reach.

Run: ``python bench/table_pickers.py [--pickers first,last,random,expert] [--once] [--limit N]``.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from collections import Counter
from importlib import resources
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controlagent.agents.loop import Answer, LoopOptions, run_design  # noqa: E402
from controlagent.agents.table import design_table  # noqa: E402
from controleval.tasks import TASK_TYPES, load_tasks  # noqa: E402


class RowPicker:
    """Answers one row of the table by a fixed rule (no language model)."""

    backend, adapter = "scripted", None

    def __init__(self, how: str, seed: int = 0):
        self.how, self.model, self.rng = how, f"row-{how}", random.Random(seed)

    def propose(self, messages, schema, context, options) -> Answer:
        rows, pick = design_table(context.spec.number, context.plant, context.requirements, context.attempts)
        i = {"first": 0, "last": len(rows) - 1, "random": self.rng.randrange(len(rows)), "expert": pick}[self.how]
        parsed = {"design": f"row {i}", "parameter": rows[i].parameter}
        return Answer(json.dumps(parsed), parsed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pickers", default="first,last,random,expert")
    ap.add_argument("--once", action="store_true", help="one design per task (no iteration)")
    ap.add_argument("--limit", type=int, default=None, help="first N tasks of each type")
    args = ap.parse_args()
    tasks = {t: v[: args.limit] for t, v in load_tasks(resources.files("controleval") / "data").items()}
    print(f"{'picker':8s} " + " ".join(f"{t[:14]:>14s}" for t in TASK_TYPES) + "  overall")
    for how in args.pickers.split(","):
        ok: Counter[str] = Counter()
        for t in TASK_TYPES:
            for task in tasks[t]:
                r = run_design(task.plant, task.requirements, RowPicker(how),
                               options=LoopOptions(compact=True, iterate=not args.once))
                ok[t] += r.success
        n = sum(len(tasks[t]) for t in TASK_TYPES)
        print(f"{how:8s} " + " ".join(f"{100 * ok[t] / len(tasks[t]):14.1f}" for t in TASK_TYPES)
              + f"  {100 * sum(ok.values()) / n:7.1f}")


if __name__ == "__main__":
    main()
