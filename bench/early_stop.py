"""Replay the early-stop rules on the traces of finished runs: what each setting would cost and save.

For every task trace of the given run directories, the loop's own :class:`Stall` is fed
the measured designs in order (an iteration counts as *exhausted* when its answer was
asked again up to the limit), once per ``PATIENCE`` / ``REFUSED`` pair. A task whose
first success comes after the iteration where that pair would have stopped it is a
success *lost*; the model calls after the stop are calls *saved*. The traces must come
from runs without an earlier stop, or with a looser one, for the count to be complete.

Run: ``python bench/early_stop.py RUN [RUN ...] [--patience 6] [--refused 2,3,4]``.
It reads the runs' ``traces/`` and writes nothing.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controlagent.agents.loop import MAX_RESAMPLES  # noqa: E402
from controlagent.agents.memory import Attempt  # noqa: E402
from controlagent.agents.stall import Stall  # noqa: E402
from controlagent.control.requirements import Requirements  # noqa: E402
from controlagent.outputs.trace_file import read_trace  # noqa: E402


def replay(trace: Path, patience: int, refused: int) -> tuple[bool, bool, int, int]:
    """(solved as run, solved with the rules, model calls as run, model calls with the rules) of one trace."""
    records = list(read_trace(trace))
    task = next((r for r in records if r.get("kind") == "task"), None)
    if task is None:
        return False, False, 0, 0
    req = Requirements.from_dict(task["requirements"])
    asked = Counter(r["iteration"] for r in records if r.get("kind") == "resample")
    stall, calls, kept, as_run, solved, stopped = Stall(patience, refused), 0, 0, False, False, False
    for r in records:
        if r.get("kind") != "iteration":
            continue
        calls += 1 + asked[r["iteration"]]
        as_run = as_run or bool(r.get("success"))
        if stopped:
            continue
        kept += 1 + asked[r["iteration"]]
        if r.get("success"):
            solved = stopped = True
            continue
        m = r.get("metrics")
        perf = None if m is None else SimpleNamespace(stable=m["stable"], settling_time=m["settling_time"],
                                                      phase_margin=m["phase_margin"])
        stall.add(Attempt(list(r.get("parameter") or []), perf), req, asked[r["iteration"]] >= MAX_RESAMPLES)
        stopped = stall.reason() is not None
    return as_run, solved, calls, kept


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--patience", type=lambda s: [int(x) for x in s.split(",")], default=[6])
    ap.add_argument("--refused", type=lambda s: [int(x) for x in s.split(",")], default=[2, 3, 4])
    args = ap.parse_args(argv)
    traces = [t for run in args.runs for t in sorted((run / "traces").glob("*.jsonl"))]
    if not traces:
        sys.exit("early_stop: no traces under the given run directories")
    print(f"{len(traces)} traces from {len(args.runs)} run(s)")
    for patience in args.patience:
        for refused in args.refused:
            rows = [replay(t, patience, refused) for t in traces]
            lost = sum(a and not b for a, b, _, _ in rows)
            calls = sum(c for _, _, c, _ in rows)
            kept = sum(k for _, _, _, k in rows)
            print(f"PATIENCE {patience} REFUSED {refused}: solved {sum(b for _, b, _, _ in rows)} "
                  f"(as run {sum(a for a, _, _, _ in rows)}, lost {lost}), model calls {kept} of {calls} "
                  f"({100 * (calls - kept) / calls:.1f}% saved)")


if __name__ == "__main__":
    main()
