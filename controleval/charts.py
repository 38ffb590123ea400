"""The PNG charts of ``eval report`` and ``eval compare`` (matplotlib Figures, never pyplot).

* :func:`errors_chart`: mean normalised settling-time and phase-margin errors per
  iteration, one line per task type;
* :func:`budget_chart`: the ASR each iteration budget would have given;
* :func:`asr_chart`: ASR per task type, one bar per run, with the paper's GPT-4o marks
  beside paper-protocol runs only.

Lines that coincide (six task types all at 0% error) are drawn once with all their
names in the legend, so no series hides under another; iteration axes have integer
ticks; a spike far above the rest is clipped at the top of the axis, marked, and named
in a note under the chart.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from controlagent.outputs.files import save_figure

STYLES = [(m, ls) for ls in ("-", "--", ":") for m in ("o", "s", "^", "D", "v", "P", "X")]
#: A value this many times the 90th percentile of the others (and above 100) is clipped.
SPIKE_FACTOR = 3.0


def _title(text: str, width: int = 80) -> str:
    return "\n".join(textwrap.wrap(text, width)) or text


def merged(curves: dict[str, list[tuple[int, float]]]) -> list[tuple[list[str], list[tuple[int, float]]]]:
    """Group series with the same points: (names, points), first appearance order.

    >>> merged({"a": [(1, 0.0)], "b": [(1, 0.0)], "c": [(1, 2.0)]})
    [(['a', 'b'], [(1, 0.0)]), (['c'], [(1, 2.0)])]
    """
    groups: list[tuple[list[str], list[tuple[int, float]]]] = []
    for name, pts in curves.items():
        key = [(k, round(v, 9)) for k, v in pts]
        for names, other in groups:
            if [(k, round(v, 9)) for k, v in other] == key:
                names.append(name)
                break
        else:
            groups.append(([name], pts))
    return groups


def spike_cap(values: Sequence[float]) -> float | None:
    """The y limit that clips a spike, or None when nothing stands far above the rest.

    >>> spike_cap([0, 5, 10, 12, 3000])
    36.0
    >>> spike_cap([0, 5, 10, 12, 30]) is None
    True
    """
    finite = sorted(v for v in values if math.isfinite(v))
    if len(finite) < 3 or finite[-1] <= 100:
        return None
    rest = finite[:-1]
    p90 = rest[min(len(rest) - 1, int(0.9 * len(rest)))]
    cap = max(SPIKE_FACTOR * max(p90, 1.0), 10.0)
    return cap if finite[-1] > cap else None


def _draw_lines(ax: Any, curves: dict[str, list[tuple[int, float]]], emphasise: str | None = None) -> list[str]:
    """Draw the merged curves; return notes about clipped points."""
    cap = spike_cap([v for pts in curves.values() for _, v in pts])
    notes: list[str] = []
    clipped: dict[int, int] = {}
    for i, (names, pts) in enumerate(merged(curves)):
        marker, ls = STYLES[i % len(STYLES)]
        label = " = ".join(names) if len(names) <= 3 else f"{', '.join(names[:-1])} and {names[-1]} (equal)"
        label = "\n".join(textwrap.wrap(label, 42))
        bold = emphasise in names
        ks = [k for k, _ in pts]
        vs = [min(v, cap) if cap is not None else v for _, v in pts]
        line, = ax.plot(ks, vs, marker=marker, ls=ls, ms=4 if not bold else 5, lw=2.5 if bold else 1.3,
                        color="black" if bold else None, label=label)
        if cap is not None:
            for k, (_, v) in zip(ks, pts):
                if v > cap:
                    above = clipped.get(k, 0)  # several spikes at one iteration: labels stacked, not overlapping
                    clipped[k] = above + 1
                    ax.plot([k], [cap], marker="^", ms=9, color=line.get_color(), clip_on=False)
                    ax.annotate(f"{v:.0f}%", (k, cap), textcoords="offset points", xytext=(6, -10 - 10 * above),
                                fontsize=7, color=line.get_color())
                    notes.append(f"{' = '.join(names)} reaches {v:.0f}% at iteration {k}")
    if cap is not None:
        ax.set_ylim(top=cap * 1.05)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    kmax = max((k for pts in curves.values() for k, _ in pts), default=1)
    ax.set_xlim(0.5, kmax + 0.5)
    return notes


def errors_chart(label: str, curves: dict[str, dict[str, list[float | None]]]) -> Figure:
    """Mean normalised errors per iteration (``metrics.error_curves``), settling time and phase margin."""
    fig = Figure(figsize=(12, 6.2), layout="constrained")
    axes = fig.subplots(1, 2)
    notes: list[str] = []
    for ax, key, what in zip(axes, ("settling_time_error", "phase_margin_error"), ("settling-time", "phase-margin")):
        series = {t: [(k + 1, v) for k, v in enumerate(c[key]) if v is not None] for t, c in curves.items()}
        series = {t: pts for t, pts in series.items() if pts}
        notes += [f"{what}: {n}" for n in _draw_lines(ax, series)]
        ax.set_xlabel("iteration")
        ax.set_ylabel(f"mean normalised {what} error (%)")
        ax.set_title(f"{what} error", fontsize=10)
        ax.grid(alpha=0.3)
        if series:
            handles, labels = ax.get_legend_handles_labels()
            wide = max(len(x) for x in labels) > 24
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=1 if wide else 2)
    fig.suptitle(_title(f"{label}: mean normalised error per iteration", 120), fontsize=11)
    if notes:
        fig.text(0.01, 0.005, _title("clipped (value marked at the top): " + "; ".join(notes), 160), fontsize=7,
                 va="bottom")
        fig.get_layout_engine().set(rect=(0, 0.06, 1, 0.94))
    return fig


def budget_chart(label: str, curves: dict[str, list[float]], overall: str) -> Figure:
    """ASR (%) within k iterations, k = 1..max, one line per type and the overall in black."""
    fig = Figure(figsize=(10, 5), layout="constrained")
    ax = fig.subplots()
    series = {t: [(k + 1, v) for k, v in enumerate(c)] for t, c in curves.items()}
    _draw_lines(ax, series, emphasise=overall)
    ax.set_xlabel("iteration budget k")
    ax.set_ylabel("ASR within k iterations (%)")
    ax.set_ylim(-2, 104)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title(_title(f"{label}: success vs iteration budget", 120), fontsize=10)
    return fig


def asr_chart(groups: Sequence[str], tick_labels: Sequence[str], runs: Sequence[dict[str, Any]], title: str,
              reference_label: str = "GPT-4o (paper)") -> Figure:
    """Horizontal grouped bars: one group per task type, one bar per run, its value at the end.

    Each run is ``{"label": str, "values": [ASR or None per group], "reference": [value
    or None per group] or None}``; a reference draws a black mark on that run's bars
    (given for paper-protocol runs only).
    """
    n = max(len(runs), 1)
    bar = 0.84 / n
    height = max(4.0, 1.6 + len(groups) * (0.13 * n + 0.12))
    fig = Figure(figsize=(10, height), layout="constrained")
    ax = fig.subplots()
    marked = False
    for i, run in enumerate(runs):
        ys = [g + (i - (n - 1) / 2) * bar for g in range(len(groups))]
        values = run["values"]
        bars = ax.barh(ys, [v or 0.0 for v in values], bar * 0.9, label=run["label"])
        ax.bar_label(bars, labels=["" if v is None else f"{v:.1f}" if v < 100 else "100" for v in values],
                     fontsize=7, padding=2)
        ref = run.get("reference")
        if ref:
            for y, r in zip(ys, ref):
                if r is not None:
                    ax.plot([r, r], [y - bar * 0.5, y + bar * 0.5], color="black", lw=2,
                            label=None if marked else reference_label)
                    marked = True
    ax.set_yticks(range(len(groups)), list(tick_labels), fontsize=10)
    ax.set_ylim(len(groups) - 0.5, -0.5)  # first type on top, no empty band above or below
    for g in range(1, len(groups)):
        ax.axhline(g - 0.5, color="0.85", lw=0.8)
    ax.set_xlabel("ASR (%): mean over trials of the share of tasks solved")
    ax.set_xlim(0, 112)
    ax.grid(axis="x", alpha=0.3)
    fig.legend(fontsize=9, loc="outside lower center", ncol=2 if n + marked > 2 else n + marked)
    ax.set_title(_title(title, 90), fontsize=11)
    return fig


def save(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``path``."""
    return save_figure(fig, path, dpi=110)
