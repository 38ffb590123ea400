"""A ControlEval run directory read back, and what every report of runs prints from it.

:class:`RunData` (:func:`load_run`) holds a run's manifest and rows; its protocol
(:func:`run_protocol`) labels every table row; :func:`reference_rows` says which of the
paper's rows may stand beside the runs. :mod:`controleval.report` and
:mod:`controleval.compare` both build on this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from controlagent.protocols import NO_LLM, PAPER, paper_rows_apply
from controleval import metrics
from controleval.membership import split_rows, warning
from controleval.methods import Row
from controleval.metrics import HEADINGS, OVERALL
from controleval.runner import read_manifest, read_results
from controleval.tasks import ALL_TYPES, TASK_TYPES

#: Short names of the task types for table rows and chart ticks (unambiguous, unlike the paper's).
SHORT: dict[str, str] = dict(zip(TASK_TYPES, (
    "1st stb fast", "1st stb mod", "1st stb slow", "2nd stb fast", "2nd stb mod", "2nd stb slow",
    "1st ustb", "2nd ustb", "1st delay", "higher"))) | {
    t: h for t, h in HEADINGS.items() if t not in TASK_TYPES} | {OVERALL: "overall"}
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
    left_out: tuple[str, ...] = ()  # the rows the manifest did not ask for, one note each (membership)

    @property
    def label(self) -> str:
        m = self.manifest
        who = "" if m.get("backend") in ("expert", "none") else f" ({m.get('model')}"
        who += f"+{m['adapter']}" if who and m.get("adapter") else ""
        return f"{self.path.name}: {m.get('method')}" + (who + ")" if who else "")

    @property
    def warning(self) -> str | None:
        """One line naming the rows left out, or None."""
        return warning(str(self.path / "results.jsonl"), self.left_out) if self.left_out else None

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
    """Read a run directory: its manifest and the complete rows the manifest asked for
    (the others are noted in :attr:`RunData.left_out`, see :mod:`controleval.membership`)."""
    path = Path(path)
    manifest = read_manifest(path)
    rows, left_out = split_rows(manifest, sorted(read_results(path).values(), key=lambda r: r.key))
    return RunData(path, manifest, rows, tuple(left_out))


def md(value: object) -> str:
    r"""``value`` as text fit for one markdown table cell: ``|`` escaped, line breaks as spaces.

    >>> md("a|b\nc")
    'a\\|b c'
    """
    return " ".join(str(value).replace("\\", "\\\\").replace("|", "\\|").split())


def cell(v: float | None, digits: int = 1) -> str:
    """A table cell: ``-`` for a value that is missing or not finite (reports never print nan/inf)."""
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"
