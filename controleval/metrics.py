"""ControlEval scores: ASR, AgSR, iterations, cost, budget curves and convergence curves.

With T trials of N tasks of one type and ``S_ij = 1`` when trial j solved task i (``docs/metrics.md``):

* **ASR** = mean over trials of the per-trial success rate (pass@1 averaged);
* **AgSR** = fraction of tasks solved in at least one trial (pass@T);
* mean iterations of the successful runs, and tokens and seconds per task (per row);
* **first-design success** = ASR had the budget been one iteration (solved by the first design).

"Overall" pools every row of the run the same way (per-trial rate over all tasks, then
the mean over trials), which equals the mean of the per-type ASRs when every type has
the same number of tasks. The paper's reference numbers (GPT-4o, 5 trials, 50 tasks per
type) are kept here as data for the reports.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Collection, Iterable, Sequence

from controlagent.control.requirements import Requirements, normalised_errors
from controlagent.outputs.trace_file import read_trace
from controleval.methods import TASK_RECORD, Row
from controleval.tasks import ALL_TYPES, ENGINEERING_TYPES, TASK_TYPES, TUNING_TYPES

OVERALL = "overall"

#: Column headings of the paper's tables, in :data:`TASK_TYPES` order.
HEADINGS: dict[str, str] = dict(zip(TASK_TYPES, (
    "1st stb fast", "mod", "slow", "2nd stb fast", "mod", "slow", "1st ustb", "2nd ustb", "delay", "higher"))) | dict(
    zip(ENGINEERING_TYPES, ("integrator", "double int", "int + lags", "unstable", "RHP zero", "resonance",
                            "delay + lag", "delay + 2 lags", "time scale"))) | dict(
    zip(TUNING_TYPES, ("lag chain", "lags + delay", "FOPDT", "SOPDT", "integrating", "inverse resp.", "four lags",
                       "lag + mode", "cond. stable")))

#: The paper's ASR (%) per type, in :data:`TASK_TYPES` order.
PAPER_ASR: dict[str, tuple[float, ...]] = {
    "zero-shot": (8.0, 19.2, 10.0, 14.0, 18.4, 13.2, 5.2, 0.4, 15.6, 2.0),
    "zero-shot CoT": (26.8, 3.2, 0.4, 12.4, 18.8, 12.0, 4.4, 0.8, 8.8, 8.0),
    "few-shot": (12.4, 19.6, 15.6, 12.0, 12.4, 15.2, 14.0, 29.2, 11.6, 12.0),
    "few-shot CoT": (11.2, 21.6, 21.2, 7.6, 14.0, 25.6, 6.0, 22.4, 16.0, 16.4),
    "PIDtune": (56.0, 90.4, 86.4, 81.6, 98.8, 77.6, 30.4, 10.8, 100.0, 50.0),
    "ControlAgent": (100.0, 100.0, 100.0, 100.0, 98.8, 90.8, 97.2, 96.8, 97.2, 82.0),
}
#: The paper's ASR (%) with the gain-margin requirement added.
PAPER_ASR_GM: dict[str, tuple[float, ...]] = {
    "PIDtune": (56.0, 90.4, 86.4, 65.2, 54.8, 75.2, 0.0, 0.0, 100.0, 16.0),
    "ControlAgent": PAPER_ASR["ControlAgent"],
}
PAPER_AGSR: dict[str, tuple[float, ...]] = {"ControlAgent": (100.0,) * 9 + (96.0,)}
PAPER_ITERATIONS: dict[str, tuple[float | None, ...]] = {"ControlAgent": (2.74, 1.78, 2.19) + (None,) * 7}
#: Which paper row a method of ours corresponds to.
PAPER_NAME = {"zero-shot": "zero-shot", "zero-shot-cot": "zero-shot CoT", "few-shot": "few-shot",
              "few-shot-cot": "few-shot CoT", "pidtune": "PIDtune", "controlagent": "ControlAgent"}


def paper_overall(values: Sequence[float | None]) -> float | None:
    """Mean of a paper row over its types (the paper has 50 tasks of each)."""
    known = [v for v in values if v is not None]
    return statistics.fmean(known) if len(known) == len(values) else None


@dataclass(frozen=True)
class Stats:
    """Scores of one group of rows (one type, or the whole run); rates in %."""

    tasks: int
    trials: int
    runs: int
    asr: float | None
    agsr: float | None
    mean_iterations: float | None
    tokens_per_task: float | None
    seconds_per_task: float | None
    first_design: float | None = None
    seconds_per_iteration: float | None = None  # all rows' seconds over all their iterations


def stats(rows: Sequence[Row], field: str = "success") -> Stats:
    """ASR, AgSR and costs of ``rows``; ``field`` picks ``success`` or ``success_gm``."""
    if not rows:
        return Stats(0, 0, 0, None, None, None, None, None)
    by_trial: dict[int, list[bool]] = defaultdict(list)
    first_by_trial: dict[int, list[bool]] = defaultdict(list)
    by_task: dict[tuple[str, int], bool] = defaultdict(bool)
    for r in rows:
        ok = bool(getattr(r, field))
        by_trial[r.trial].append(ok)
        first_by_trial[r.trial].append(ok and r.iterations == 1)
        by_task[(r.type, r.id)] |= ok
    asr = statistics.fmean(sum(v) / len(v) for v in by_trial.values()) * 100
    first = statistics.fmean(sum(v) / len(v) for v in first_by_trial.values()) * 100
    agsr = sum(by_task.values()) / len(by_task) * 100
    won = [r.iterations for r in rows if getattr(r, field)]
    return Stats(len(by_task), len(by_trial), len(rows), asr, agsr, statistics.fmean(won) if won else None,
                 statistics.fmean(r.tokens.get("prompt", 0) + r.tokens.get("completion", 0) for r in rows),
                 statistics.fmean(r.seconds for r in rows), first, seconds_per_iteration(rows))


def seconds_per_iteration(rows: Sequence[Row]) -> float | None:
    """Wall seconds of the rows over their design iterations (None without an iteration)."""
    iterations = sum(r.iterations for r in rows)
    return sum(r.seconds for r in rows) / iterations if iterations else None


def by_type(rows: Iterable[Row], field: str = "success") -> dict[str, Stats]:
    """:func:`stats` per task type present (paper order), plus ``"overall"``."""
    rows = list(rows)
    groups: dict[str, list[Row]] = defaultdict(list)
    for r in rows:
        groups[r.type].append(r)
    out = {t: stats(groups[t], field) for t in ALL_TYPES if t in groups}
    out[OVERALL] = stats(rows, field)
    return out


def budget_curves(rows: Iterable[Row], max_k: int | None = None) -> dict[str, list[float]]:
    """ASR (%) had the budget been k iterations, for k = 1..max_k, per type and overall.

    The loop stops at its first success, so a run that succeeded after ``n`` iterations
    counts as solved for every budget ``k >= n``.
    """
    rows = list(rows)
    if not rows:
        return {}
    max_k = max_k or max(r.iterations for r in rows)
    groups: dict[str, list[Row]] = defaultdict(list)
    for r in rows:
        groups[r.type].append(r)
    order = [t for t in ALL_TYPES if t in groups] + [OVERALL]
    groups[OVERALL] = rows

    def asr_within(group: list[Row], k: int) -> float:
        by_trial: dict[int, list[bool]] = defaultdict(list)
        for r in group:
            by_trial[r.trial].append(r.success and r.iterations <= k)
        return statistics.fmean(sum(v) / len(v) for v in by_trial.values()) * 100

    return {t: [asr_within(groups[t], k) for k in range(1, max_k + 1)] for t in order}


@dataclass(frozen=True)
class _Measured:
    """The two figures :func:`normalised_errors` reads from a measured design."""

    settling_time: float | None
    phase_margin: float


def _number(x: Any) -> float | None:
    """A metric as stored in JSON (``"inf"`` strings included) back to a float."""
    return None if x is None else float(x)


def trace_errors(path: Path) -> tuple[str, list[tuple[float | None, float | None]]] | None:
    """``(type, [(settling-time error %, phase-margin error %) per iteration])`` of one trace.

    An iteration whose answer could not be measured gives ``(None, None)``; an unstable
    design has no settling time, so its settling-time error is None.
    """
    task_type, req, out = None, None, []
    for rec in read_trace(path):
        if rec.get("kind") == TASK_RECORD:
            task_type, req = rec["type"], Requirements.from_dict(rec["requirements"])
        elif rec.get("kind") == "iteration" and req is not None:
            m = rec.get("metrics")
            if not m:
                out.append((None, None))
                continue
            measured = _Measured(_number(m.get("settling_time")), _number(m.get("phase_margin")) or 0.0)
            err = normalised_errors(measured, req)
            out.append((err["settling_time_error"], err["phase_margin_error"]))
    return (task_type, out) if task_type is not None else None


def error_curves(run_dir: str | Path, names: Collection[str] | None = None) -> dict[str, dict[str, list[float | None]]]:
    """Mean normalised errors per iteration and type, from a run's traces (``docs/metrics.md``).

    ``names``: only the trace files of these names (the rows a report counts); None: all.

    Each trace is extended to the longest in its type with its last value (0 once the
    design succeeded: the loop stopped there). The mean at an iteration is over the
    traces that have a value there; None when none has.
    """
    per_type: dict[str, list[list[tuple[float | None, float | None]]]] = defaultdict(list)
    for path in sorted((Path(run_dir) / "traces").glob("*.jsonl")):
        if names is not None and path.name not in names:
            continue
        got = trace_errors(path)
        if got is not None and got[1]:
            per_type[got[0]].append(got[1])
    out: dict[str, dict[str, list[float | None]]] = {}
    for t in [t for t in ALL_TYPES if t in per_type]:
        curves = per_type[t]
        n = max(len(c) for c in curves)
        padded = [c + [c[-1]] * (n - len(c)) for c in curves]
        out[t] = {name: [_mean(c[k][j] for c in padded) for k in range(n)]
                  for j, name in enumerate(("settling_time_error", "phase_margin_error"))}
    return out


def _mean(values: Iterable[float | None]) -> float | None:
    known = [v for v in values if v is not None and math.isfinite(v)]
    return statistics.fmean(known) if known else None
