"""Markdown reports and plots of ControlEval runs, in the layout of the paper's tables.

:func:`write_report` renders one or more run directories side by side and writes the
convergence plots (PNG) next to the markdown file; :func:`compare` (in
:mod:`controleval.compare`) sets several runs side by side with differences.

Every run is labelled with its protocol (:func:`run_protocol`): ``paper`` (the model
writes every design number), ``assisted`` (the prompt carries Python's design table) or
``none`` (no language model). The paper's GPT-4o reference rows are shown only beside a
``paper`` run (the paper's PIDtune row also beside a run without an LLM, our pidtune),
since an assisted score is not the paper's experiment.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from controlagent.outputs import check_out_file, prepare_dir, write_text
from controlagent.protocols import NO_LLM, PAPER, paper_rows_apply
from controleval import metrics
from controleval.methods import Row
from controleval.metrics import HEADINGS, OVERALL, Stats
from controleval.runner import read_manifest, read_results
from controleval.tasks import ALL_TYPES, TASK_TYPES

COLUMNS = list(TASK_TYPES) + [OVERALL]


def columns(runs: Sequence[RunData]) -> list[str]:
    """The table columns: the paper's ten types and overall, or, when a run holds other
    types (the engineering suite's families), the types present and overall."""
    present = {r.type for run in runs for r in run.rows}
    if present <= set(TASK_TYPES):
        return COLUMNS
    return [t for t in ALL_TYPES if t in present] + [OVERALL]


def method_protocol(method: str | None) -> str:
    """The protocol a method implies when the run recorded none (runs made before the key).

    The loop with Python's design table in its prompt (``controlagent``, ``expert`` and
    the ablations that keep the table) is ``assisted``; the loop without it
    (the removed ``no-table``, ``no-python``) and the one-call baselines are ``paper``; ``pidtune``
    uses no language model (``none``). An unknown method gives ``unknown``.
    """
    from controleval.methods import METHODS

    if method == "no-table":  # the removed method that ran the loop without the table
        return PAPER.name
    m = METHODS.get(method or "")
    if m is None:
        return "unknown"
    if m.kind == "loop" and not m.switches.python_agent:
        return PAPER.name
    return m.default_protocol


def run_protocol(manifest: dict[str, Any], rows: Sequence[Row] = ()) -> str:
    """The protocol of a run: the manifest's ``protocol``, else its rows', else its method's.

    Rows that disagree give ``mixed``.
    """
    if manifest.get("protocol"):
        return str(manifest["protocol"])
    seen = {str(p) for p in (getattr(r, "protocol", None) for r in rows) if p}
    if seen:
        return seen.pop() if len(seen) == 1 else "mixed"
    return method_protocol(manifest.get("method"))


@dataclass(frozen=True)
class RunData:
    """A run directory read back: its manifest and rows."""

    path: Path
    manifest: dict[str, Any]
    rows: list[Row]

    @property
    def label(self) -> str:
        m = self.manifest
        who = "" if m.get("backend") in ("expert", "none") else f" ({m.get('model')}"
        who += f"+{m['adapter']}" if who and m.get("adapter") else ""
        return f"{self.path.name}: {m.get('method')}" + (who + ")" if who else "")

    @property
    def protocol(self) -> str:
        """``paper``, ``assisted``, ``none`` (no LLM), ``mixed`` or ``unknown``; see :func:`run_protocol`."""
        return run_protocol(self.manifest, self.rows)

    @property
    def tagged(self) -> str:
        """:attr:`label` with the protocol, as every table row shows it."""
        return f"{self.label} [{self.protocol}]"


def reference_rows(runs: Sequence[RunData], names: Sequence[str] | None = None) -> list[str]:
    """The paper rows (of ``names``, default all) that may stand beside these runs.

    All of them beside a ``paper`` run; only PIDtune beside a run without an LLM; none
    beside assisted runs alone.
    """
    protocols = {r.protocol for r in runs}
    allowed = (set(metrics.PAPER_ASR) if any(map(paper_rows_apply, protocols))
               else {"PIDtune"} if NO_LLM in protocols else set())
    return [n for n in (metrics.PAPER_ASR if names is None else names) if n in allowed]


def reference_note(runs: Sequence[RunData], shown: Sequence[str], wanted: Sequence[str]) -> str:
    """One sentence saying which paper rows were left out and why ('' when none was)."""
    left = [n for n in wanted if n not in shown]
    if not left:
        return ""
    if any(r.type not in TASK_TYPES for run in runs for r in run.rows):
        return (f"The paper's rows ({', '.join(left)}) are left out: these runs hold task types the paper has no "
                "numbers for (the engineering suite's families).")
    return (f"The paper's rows ({', '.join(left)}) are left out: none of these runs used the paper protocol "
            "(the model writes every design number, no design table in the prompt).")


def load_run(path: str | Path) -> RunData:
    """Read a run directory (manifest and complete rows)."""
    path = Path(path)
    return RunData(path, read_manifest(path), sorted(read_results(path).values(), key=lambda r: r.key))


def _cell(v: float | None, digits: int = 1) -> str:
    """A table cell: ``-`` for a value that is missing or not finite (reports never print nan/inf)."""
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _table(first: str, rows: Sequence[tuple[str, Sequence[str]]], cols: Sequence[str] = COLUMNS) -> str:
    head = [first] + [HEADINGS.get(c, c) for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join([name, *cells]) + " |" for name, cells in rows]
    return "\n".join(lines)


def _ours(runs: Sequence[RunData], pick: Callable[[Stats], float | None], field: str = "success",
          digits: int = 1, cols: Sequence[str] = COLUMNS) -> list[tuple[str, list[str]]]:
    out = []
    for run in runs:
        table = metrics.by_type(run.rows, field)
        out.append((run.tagged, [_cell(pick(table[c]) if c in table else None, digits) for c in cols]))
    return out


def _paper(rows: dict[str, tuple[float | None, ...]], digits: int = 1,
           shown: Sequence[str] | None = None) -> list[tuple[str, list[str]]]:
    return [(f"paper: {name} [paper]", [_cell(v, digits) for v in values]
             + [_cell(metrics.paper_overall(values), digits)])
            for name, values in rows.items() if shown is None or name in shown]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "run"


def plot_errors(run: RunData, path: Path) -> Path | None:
    """Mean settling-time and phase-margin errors per iteration, one line per type (coinciding lines merged)."""
    curves = metrics.error_curves(run.path)
    if not curves:
        return None
    from controleval.charts import errors_chart, save
    from controleval.compare import SHORT

    return save(errors_chart(run.tagged, {SHORT.get(t, t): c for t, c in curves.items()}), path)


def plot_budget(run: RunData, path: Path) -> Path | None:
    """ASR had the iteration budget been k, for k = 1..max, one line per type."""
    curves = metrics.budget_curves(run.rows)
    if not curves:
        return None
    from controleval.charts import budget_chart, save
    from controleval.compare import SHORT

    curves = {SHORT.get(t, t): c for t, c in curves.items()}
    trials = len({row.trial for row in run.rows})
    tasks = len({(row.type, row.id) for row in run.rows})
    return save(budget_chart(f"{run.tagged}, {tasks} tasks x {trials} trial(s)", curves, SHORT[OVERALL]), path)


def render(runs: Sequence[RunData], plots: dict[str, list[tuple[str, Path]]] | None = None) -> str:
    """The markdown text of a report on ``runs`` (``plots``: run label -> (caption, file))."""
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    parts = [f"# ControlEval report\n\nGenerated {now}.\n"]
    info = ["| run | method | protocol | backend | model | adapter | trials | rows | tasks |",
            "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        m = r.manifest
        trials = len({row.trial for row in r.rows})
        info.append(f"| {r.path.name} | {m.get('method')} | {r.protocol} | {m.get('backend')} | {m.get('model')} | "
                    f"{m.get('adapter') or '-'} | {trials} | {len(r.rows)} | {m.get('tasks', {}).get('source')} |")
    parts.append("\n".join(info))
    cols = columns(runs)
    shown = reference_rows(runs) if cols == COLUMNS else []
    note = reference_note(runs, shown, list(metrics.PAPER_ASR)) if cols == COLUMNS else (
        "These runs hold task types outside ControlEval's ten (the engineering suite's families), so the "
        "paper's rows, which have no such columns, are left out.")
    if note:
        parts.append(note)

    def paper(rows: dict[str, tuple[float | None, ...]], digits: int = 1) -> list[tuple[str, list[str]]]:
        return _paper(rows, digits, shown)

    def table(rows: Sequence[tuple[str, Sequence[str]]]) -> str:
        return _table("method", rows, cols)

    def ours(pick: Callable[[Stats], float | None], field: str = "success", digits: int = 1) -> list[tuple[str, list[str]]]:
        return _ours(runs, pick, field, digits, cols)

    parts.append("## Average success rate (ASR, %)\n\nMean over trials of the share of tasks solved. Rows marked "
                 "*paper* are the published GPT-4o numbers (5 trials, 50 tasks per type), for reference.\n\n"
                 + table(ours(lambda s: s.asr) + paper(metrics.PAPER_ASR)))
    parts.append("## Solved in at least one trial (AgSR, %)\n\n"
                 + table(ours(lambda s: s.agsr) + paper(metrics.PAPER_AGSR)))
    parts.append("## Solved by the first design (%)\n\n" + table(ours(lambda s: s.first_design)))
    parts.append("## Mean iterations of successful runs\n\n"
                 + table(ours(lambda s: s.mean_iterations, digits=2) + paper(metrics.PAPER_ITERATIONS, digits=2)))
    parts.append("## Cost per task\n\nTokens (prompt + completion) and wall seconds per row.\n\n"
                 + table([(f"{n} tokens", c) for n, c in ours(lambda s: s.tokens_per_task, digits=0)]
                         + [(f"{n} seconds", c) for n, c in ours(lambda s: s.seconds_per_task, digits=3)]))
    parts.append("## With the gain-margin requirement (ASR, %)\n\nThe final design of each row checked again with "
                 "the task's `gain_margin_min` added.\n\n"
                 + table(ours(lambda s: s.asr, field="success_gm") + paper(metrics.PAPER_ASR_GM)))
    if plots:
        section = ["## Convergence\n\nNormalised errors (docs/metrics.md) averaged over the tasks of each type at every "
                   "iteration (a finished run keeps its last value), and the ASR each iteration budget would give."]
        for label, files in plots.items():
            section.append(f"### {label}\n\n" + "\n\n".join(f"![{cap}]({p.name})" for cap, p in files))
        parts.append("\n\n".join(section))
    return "\n\n".join(parts) + "\n"


def write_report(run_dirs: Sequence[str | Path], out: str | Path | None = None) -> Path:
    """Write the markdown report (default ``RUNDIR/report.md``) and its PNG plots beside it."""
    runs = [load_run(p) for p in run_dirs]
    out = Path(out) if out is not None else runs[0].path / "report.md"
    prepare_dir(out.parent)
    check_out_file(out)
    plots: dict[str, list[tuple[str, Path]]] = {}
    for i, run in enumerate(runs):
        stem = f"{out.stem}_{_slug(run.path.name)}" + (f"_{i}" if len(runs) > 1 else "")
        made = [("errors", plot_errors(run, out.with_name(f"{stem}_errors.png"))),
                ("ASR vs budget", plot_budget(run, out.with_name(f"{stem}_budget.png")))]
        plots[run.label] = [(cap, p) for cap, p in made if p is not None]
    write_text(out, render(runs, plots))
    return out


def compare(run_dirs: Sequence[str | Path], paper: Sequence[str] = ()) -> str:
    """The markdown comparison of several runs; see :func:`controleval.compare.compare`."""
    from controleval.compare import compare as _compare

    return _compare(run_dirs, paper)
