"""Markdown reports and plots of ControlEval runs, in the layout of the paper's tables.

:func:`write_report` renders one or more run directories side by side and writes the
convergence plots (PNG) next to the markdown file; :func:`controleval.compare.compare`
sets several runs side by side with differences. Both read runs through
:mod:`controleval.rundata`.

Every run is labelled with its protocol (:func:`controleval.rundata.run_protocol`): ``paper`` (the model
writes every design number), ``assisted`` (the prompt carries Python's design table) or
``none`` (no language model). The paper's GPT-4o reference rows are shown only beside a
``paper`` run (the paper's PIDtune row also beside a run without an LLM, our pidtune),
since an assisted score is not the paper's experiment.
"""

from __future__ import annotations

import datetime as _dt
import re
from pathlib import Path
from typing import Callable, Sequence

from controlagent.outputs.files import check_out_file, prepare_dir, write_text
from controleval import metrics
from controleval.metrics import HEADINGS, OVERALL, Stats
from controleval.rundata import COLUMNS, SHORT, RunData, cell, columns, load_run, md, reference_note, reference_rows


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
        out.append((md(run.tagged), [cell(pick(table[c]) if c in table else None, digits) for c in cols]))
    return out


def _paper(rows: dict[str, tuple[float | None, ...]], digits: int = 1,
           shown: Sequence[str] | None = None) -> list[tuple[str, list[str]]]:
    return [(f"paper: {name} [paper]", [cell(v, digits) for v in values]
             + [cell(metrics.paper_overall(values), digits)])
            for name, values in rows.items() if shown is None or name in shown]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "run"


def plot_errors(run: RunData, path: Path) -> Path | None:
    """Mean settling-time and phase-margin errors per iteration, one line per type (coinciding lines merged)."""
    from controleval.runner import trace_path

    curves = metrics.error_curves(run.path, {trace_path(run.path, r.key).name for r in run.rows})
    if not curves:
        return None
    from controleval.charts import errors_chart, save

    return save(errors_chart(run.tagged, {SHORT.get(t, t): c for t, c in curves.items()}), path)


def plot_budget(run: RunData, path: Path) -> Path | None:
    """ASR had the iteration budget been k, for k = 1..max, one line per type."""
    curves = metrics.budget_curves(run.rows)
    if not curves:
        return None
    from controleval.charts import budget_chart, save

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
        values = [r.path.name, m.get("method"), r.protocol, m.get("backend"), m.get("model"), m.get("adapter") or "-",
                  trials, len(r.rows), (m.get("tasks") or {}).get("source")]
        info.append("| " + " | ".join(md(v) for v in values) + " |")
    parts.append("\n".join(info))
    left_out = [r.warning for r in runs if r.warning]
    if left_out:
        parts.append("\n".join(f"> warning: {md(w)}" for w in left_out))
    cols = columns(runs)
    shown = reference_rows(runs) if cols == COLUMNS else []
    note = reference_note(runs, shown, list(metrics.PAPER_ASR)) if cols == COLUMNS else (
        "These runs hold task types outside ControlEval's ten (the engineering suite's or the tuning "
        "benchmark's families), so the "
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
    parts.append("## Cost per task\n\nTokens (prompt + completion) and wall seconds per row, and wall seconds per "
                 "design iteration. In a batched run (`--batch`) a row's seconds include the waits for the other "
                 "loops' answers decoded beside it, so they add up to more than the run's wall time.\n\n"
                 + table([(f"{n} tokens", c) for n, c in ours(lambda s: s.tokens_per_task, digits=0)]
                         + [(f"{n} seconds", c) for n, c in ours(lambda s: s.seconds_per_task, digits=3)]
                         + [(f"{n} s/iteration", c) for n, c in ours(lambda s: s.seconds_per_iteration, digits=3)]))
    parts.append("## With the gain-margin requirement (ASR, %)\n\nThe final design of each row checked again with "
                 "the task's `gain_margin_min` added.\n\n"
                 + table(ours(lambda s: s.asr, field="success_gm") + paper(metrics.PAPER_ASR_GM)))
    if plots:
        section = ["## Convergence\n\nNormalised errors (docs/metrics.md) averaged over the tasks of each type at every "
                   "iteration (a finished run keeps its last value), and the ASR each iteration budget would give."]
        for label, files in plots.items():
            section.append(f"### {md(label)}\n\n" + "\n\n".join(f"![{cap}]({p.name})" for cap, p in files))
        parts.append("\n\n".join(section))
    return "\n\n".join(parts) + "\n"


def write_report(run_dirs: Sequence[str | Path], out: str | Path | None = None,
                 warn: Callable[[str], None] | None = None) -> Path:
    """Write the markdown report (default ``RUNDIR/report.md``) and its PNG plots beside it.

    ``warn`` gets one line per run with rows its manifest did not ask for (left out).
    """
    runs = [load_run(p) for p in run_dirs]
    for run in runs:
        if run.warning and warn is not None:
            warn(run.warning)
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
