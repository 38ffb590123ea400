"""Several ControlEval runs side by side: per-type tables, a grouped bar chart, and warnings.

:func:`compare` renders the markdown (the runs, then per task type and overall: ASR with
each later run's difference to the first, AgSR, first-design success, mean iterations,
tokens and seconds per task); :func:`write_comparison` also writes it and the bar chart
(ASR per type, one bar per run) to disk. :func:`differences` lists, one line each, what
makes the runs not directly comparable: another task set, other types, another limit,
trial count, iteration budget or protocol.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from controlagent.protocols import NO_LLM, paper_rows_apply
from controleval import metrics
from controleval.metrics import OVERALL, Stats
from controleval.rundata import COLUMNS, SHORT, RunData, cell, load_run, md, reference_note, reference_rows
from controleval.runner import RunError
from controleval.tasks import ALL_TYPES, TASK_TYPES



@dataclass
class Comparison:
    """A written comparison: the markdown text, where it went, the chart, the warnings."""

    text: str
    markdown: Path | None = None
    chart: Path | None = None
    warnings: list[str] = field(default_factory=list)


def run_names(runs: Sequence[RunData]) -> list[str]:
    """Column names: each run directory's name, numbered where two share one."""
    names = [md(r.path.name) for r in runs]
    return [f"{n}#{i + 1}" if names.count(n) > 1 else n for i, n in enumerate(names)]


def _limit(run: RunData) -> int | None:
    """The largest ``--limit`` the run's invocations used (None: all tasks of each type)."""
    limits = [c.get("limit") for c in run.manifest.get("commands") or []]
    return None if not limits or None in limits else max(limits)


def _per_type_counts(run: RunData) -> dict[str, int]:
    counts: dict[str, set[int]] = {}
    for r in run.rows:
        counts.setdefault(r.type, set()).add(r.id)
    return {t: len(counts[t]) for t in ALL_TYPES if t in counts}


def differences(runs: Sequence[RunData]) -> list[str]:
    """One line per way the runs differ in what they measured (empty when they agree)."""
    names = run_names(runs)
    out: list[str] = []

    def differ(what: str, values: Sequence[Any], show: Callable[[Any], str] = str, why: str = "") -> None:
        if len({repr(v) for v in values}) > 1:
            out.append(f"the runs used different {what}: "
                       + ", ".join(f"{n} {show(v)}" for n, v in zip(names, values)) + (f" ({why})" if why else ""))

    tasks = [r.manifest.get("tasks") or {} for r in runs]
    differ("task sets", [(t.get("source"), t.get("sha256")) for t in tasks],
           lambda v: f"{v[0]} ({(v[1] or '?')[:12]})", "per-type scores are over different tasks")
    counts = [_per_type_counts(r) for r in runs]
    union = [t for t in ALL_TYPES if any(t in c for c in counts)]

    def types_of(present: tuple[str, ...]) -> str:
        missing = [SHORT[t] for t in union if t not in present]
        if not missing:
            return f"{len(present)} type(s)"
        if len(present) <= len(missing):
            return f"{len(present)} type(s) (only {', '.join(SHORT[t] for t in present) or 'none'})"
        return f"{len(present)} type(s) (without {', '.join(missing)})"

    differ("task types", [tuple(c) for c in counts], types_of, "overall pools different types")
    common = [t for t in ALL_TYPES if all(t in c for c in counts)]
    per_type = [tuple(c[t] for t in common) for c in counts]
    limits = [_limit(r) for r in runs]
    if len({repr(v) for v in per_type}) > 1 or len(set(limits)) > 1:
        shown = [f"--limit {'all' if lim is None else lim} ({_range([c[t] for t in common])} per type)"
                 for lim, c in zip(limits, counts)]
        out.append("the runs used different limits: " + ", ".join(f"{n} {s}" for n, s in zip(names, shown))
                   + " (tasks solved on different subsets)")
    differ("trial counts", [len({row.trial for row in r.rows}) for r in runs], lambda v: f"{v} trial(s)")
    differ("iteration budgets", [(r.manifest.get("options") or {}).get("max_iter") for r in runs],
           lambda v: "the agents' own" if v is None else f"--max-iter {v}")
    llm = [r.protocol for r in runs if r.protocol != NO_LLM]  # a run without an LLM fits beside either
    if len(set(llm)) > 1:
        differ("protocols", [r.protocol for r in runs],
               why="paper: the model writes every design number; assisted: the prompt carries Python's design "
               "table")
    return out


def _range(values: Sequence[int]) -> str:
    if not values:
        return "no tasks"
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}-{hi}"


def _references(runs: Sequence[RunData], extra: Sequence[str]) -> tuple[list[str], list[str]]:
    """(paper rows to show, paper rows wanted): the listed methods' own plus ``extra``."""
    from controleval.methods import METHODS

    wanted = list(extra)
    for r in runs:
        method = r.manifest.get("method") or ""
        name = metrics.PAPER_NAME.get(method)
        if name is None and paper_rows_apply(r.protocol) and method in METHODS and METHODS[method].llm \
                and METHODS[method].kind == "loop":
            name = "ControlAgent"  # the agent loop under the paper protocol is the paper's experiment
        if name is not None and (paper_rows_apply(r.protocol) or r.protocol == NO_LLM) and name not in wanted:
            wanted.append(name)
    return reference_rows(runs, wanted), wanted


def _type_table(names: Sequence[str], tables: Sequence[dict[str, Stats]], pick: Callable[[Stats], float | None],
                digits: int = 1, refs: dict[str, dict[str, float | None]] | None = None,
                diffs: bool = False) -> str:
    refs = refs or {}
    head = ["type", *names, *(f"paper: {n}" for n in refs),
            *(f"Δ {n.rsplit(' [', 1)[0]}" for n in names[1:] if diffs)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in [*ALL_TYPES, OVERALL]:
        vals = [pick(tab[t]) if t in tab else None for tab in tables]
        if all(tab.get(t) is None for tab in tables):
            continue
        cells = [cell(v, digits) for v in vals] + [cell(r.get(t), digits) for r in refs.values()]
        if diffs:
            cells += ["-" if v is None or vals[0] is None else f"{v - vals[0]:+.{digits}f}" for v in vals[1:]]
        lines.append("| " + " | ".join([SHORT.get(t, t) if t != OVERALL else OVERALL, *cells]) + " |")
    return "\n".join(lines)


def render(runs: Sequence[RunData], paper: Sequence[str] = (), chart: Path | None = None,
           warnings: Sequence[str] | None = None) -> str:
    """The markdown comparison of ``runs`` (``paper``: extra paper rows asked for)."""
    unknown = [name for name in paper if name not in metrics.PAPER_ASR]
    if unknown:
        raise RunError(f"no paper row {unknown[0]!r}; known: {', '.join(metrics.PAPER_ASR)}")
    names = [f"{n} [{md(r.protocol)}]" for n, r in zip(run_names(runs), runs)]
    warnings = [*(r.warning for r in runs if r.warning), *differences(runs)] if warnings is None else warnings
    shown, wanted = _references(runs, paper)
    if not _controleval_only(runs):
        shown = []  # the paper has no rows for the engineering suite's families, nor an overall over them
    refs = {n: dict(zip(COLUMNS, [*metrics.PAPER_ASR[n], metrics.paper_overall(metrics.PAPER_ASR[n])]))
            for n in shown}
    tables = [metrics.by_type(r.rows) for r in runs]
    info = ["| run | method | protocol | backend | model | adapter | tasks | trials | rows | ASR % | AgSR % | "
            "first design % | mean iterations | tokens/task | s/task |", "|" + "---|" * 15]
    for n, r, tab in zip(run_names(runs), runs, tables):
        m, s = r.manifest, tab[OVERALL]
        who = [m.get("method"), r.protocol, m.get("backend"), m.get("model"), m.get("adapter") or "-",
               (m.get("tasks") or {}).get("source")]
        info.append(f"| {n} | {' | '.join(md(v) for v in who)} | "
                    f"{len({row.trial for row in r.rows})} | {len(r.rows)} | {cell(s.asr)} | {cell(s.agsr)} | "
                    f"{cell(s.first_design)} | {cell(s.mean_iterations, 2)} | {cell(s.tokens_per_task, 0)} | "
                    f"{cell(s.seconds_per_task, 2)} |")
    parts = ["# ControlEval comparison", "\n".join(info)]
    if warnings:
        parts.append("\n".join(f"> warning: {md(w)}" for w in warnings))
    note = reference_note(runs, shown, wanted)
    if note:
        parts.append(note)
    parts.append("## ASR (%) per task type\n\nMean over trials of the share of tasks solved; Δ is each run "
                 "minus the first (+ better)." + (" *paper* columns are the published GPT-4o numbers." if refs else "")
                 + "\n\n" + _type_table(names, tables, lambda s: s.asr, refs=refs, diffs=len(runs) > 1))
    parts.append("## AgSR (%): solved in at least one trial\n\n" + _type_table(names, tables, lambda s: s.agsr))
    parts.append("## First-design success (%): solved at iteration 1\n\n"
                 + _type_table(names, tables, lambda s: s.first_design))
    parts.append("## Mean iterations of successful runs\n\n"
                 + _type_table(names, tables, lambda s: s.mean_iterations, digits=2))
    parts.append("## Tokens per task (prompt + completion)\n\n"
                 + _type_table(names, tables, lambda s: s.tokens_per_task, digits=0))
    parts.append("## Seconds per task\n\n" + _type_table(names, tables, lambda s: s.seconds_per_task, digits=2))
    if chart is not None:
        parts.append(f"![ASR per task type]({chart.name})")
    return "\n\n".join(parts) + "\n"


def compare(run_dirs: Sequence[str | Path], paper: Sequence[str] = ()) -> str:
    """The markdown comparison of several run directories (see :func:`render`)."""
    return render([load_run(p) for p in run_dirs], paper)


def _controleval_only(runs: Sequence[RunData]) -> bool:
    """Whether every row is of one of ControlEval's ten types (where the paper's rows apply)."""
    return all(r.type in TASK_TYPES for run in runs for r in run.rows)


def _paper_reference(run: RunData) -> list[float | None] | None:
    """The paper's GPT-4o row beside a paper-protocol run: its one-call baseline's, else ControlAgent's.

    None for any run outside the paper protocol (assisted, or without an LLM), and for a run
    with task types the paper does not have (the engineering suite).
    """
    if not paper_rows_apply(run.protocol) or not _controleval_only([run]):
        return None
    name = metrics.PAPER_NAME.get(run.manifest.get("method") or "")
    if name is None or name == "PIDtune" or name not in metrics.PAPER_ASR:
        name = "ControlAgent"  # the paper protocol is the experiment of the paper's GPT-4o loop
    row = metrics.PAPER_ASR[name]
    return [*row, metrics.paper_overall(row)]


def chart_title(runs: Sequence[RunData]) -> str:
    """``ControlEval ASR per task type: 50 tasks x 1 trial`` (ranges when the runs differ)."""
    tasks = [len({(r.type, r.id) for r in run.rows}) for run in runs]
    trials = [len({r.trial for r in run.rows}) for run in runs]
    t = _range(trials)
    return (f"ControlEval ASR per task type: {_range(tasks)} tasks x {t} trial{'s' if t != '1' else ''}, "
            f"{len(runs)} run{'s' if len(runs) != 1 else ''}")


def plot_asr(runs: Sequence[RunData], path: Path) -> Path:
    """ASR per task type present (and overall), one bar per run; GPT-4o marks beside paper-protocol runs."""
    from controleval.charts import asr_chart, save

    tables = [metrics.by_type(r.rows) for r in runs]
    groups = [t for t in [*ALL_TYPES, OVERALL] if any(t in tab for tab in tables)]
    bars = []
    for name, run, tab in zip(run_names(runs), runs, tables):
        ref = _paper_reference(run)
        bars.append({"label": f"{name} ({run.protocol})", "values": [tab[t].asr if t in tab else None for t in groups],
                     "reference": [dict(zip(COLUMNS, ref)).get(t) for t in groups] if ref else None})
    fig = asr_chart(groups, [SHORT.get(t, t) for t in groups], bars, chart_title(runs),
                    reference_label="paper's GPT-4o (on paper-protocol runs)")
    return save(fig, path)


def write_comparison(run_dirs: Sequence[str | Path], out: str | Path | None = None,
                     paper: Sequence[str] = ()) -> Comparison:
    """Write the markdown (default ``compare.md`` in the first run) and ``<stem>.png`` beside it."""
    runs = [load_run(p) for p in run_dirs]
    from controlagent.outputs.files import check_out_file, prepare_dir, write_text

    out = Path(out) if out is not None else runs[0].path / "compare.md"
    prepare_dir(out.parent)
    check_out_file(out)  # a FIFO, a device (/dev/null) or a directory is refused before anything is written
    check_out_file(out.with_suffix(".png"))
    warnings = [*(r.warning for r in runs if r.warning), *differences(runs)]
    chart = plot_asr(runs, out.with_suffix(".png"))
    text = render(runs, paper, chart, warnings)
    write_text(out, text)
    return Comparison(text, out, chart, warnings)
