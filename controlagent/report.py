"""The Markdown report of one design: request, route, history, final controller, plots."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from controlagent.agents.loop import DesignResult
from controlagent.agents.router import Route
from controlagent.memory import describe_attempt
from controlagent.plant import AGENT_CLASSES, Plant
from controlagent.requirements import Requirements, Verdict


def _fmt(x: Any, unit: str = "", digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{digits}g}{unit}"


def metric_rows(perf: Any, verdicts: dict[str, Verdict]) -> list[tuple[str, str, str, str]]:
    """(metric, measured, required, PASS/FAIL or empty) per measured figure, 4 significant digits."""
    rows = [
        ("stable", _fmt(perf.stable), "stability"),
        ("phase margin", _fmt(perf.phase_margin, " deg"), "phase_margin"),
        ("gain margin", _fmt(perf.gain_margin, " dB"), "gain_margin"),
        ("gain crossover", _fmt(perf.gain_crossover, " rad/s"), None),
        ("phase crossover", _fmt(perf.phase_crossover, " rad/s"), None),
        ("settling time (2%)", _fmt(perf.settling_time, " s"), "settling_time"),
        ("overshoot", _fmt(perf.overshoot, " %"), "overshoot"),
        ("rise time (10-90%)", _fmt(perf.rise_time, " s"), None),
        ("steady-state error", _fmt(perf.steadystate_error), "steadystate_error"),
    ]
    out = []
    for label, value, key in rows:
        v = verdicts.get(key) if key else None
        out.append((label, value, v.required if v else "", ("PASS" if v.ok else "FAIL") if v else ""))
    return out


def metrics_table(perf: Any, verdicts: dict[str, Verdict]) -> str:
    """Readable metrics table: measured value, requirement, verdict."""
    lines = [f"{'metric':<20} {'measured':>18}  {'required':<22} verdict", "-" * 72]
    for label, value, req, verdict in metric_rows(perf, verdicts):
        lines.append(f"{label:<20} {value:>18}  {req:<22} {verdict}")
    return "\n".join(lines)


def design_report(plant: Plant, req: Requirements, route: Route, result: DesignResult, backend: str,
                  model: str, adapter: str | None, table: str, plots: dict[str, Any]) -> str:
    """Markdown text of a design run; the numbers are the ones in the trace."""
    b = result.best
    lines = [
        "# Controller design report", "",
        f"- plant: `G(s) = {plant}`",
        f"- requirements: {req.describe()}",
        f"- agent: {route.agent} ({AGENT_CLASSES[route.agent]}); computed {route.computed_agent}, "
        f"LLM said {route.llm_agent if route.llm_agent is not None else 'n/a'}",
        f"- backend: {backend}, model: {model}" + (f", adapter: {adapter}" if adapter else ""),
        f"- outcome: **{'success' if result.success else 'not met'}** after {result.iterations} iteration(s): "
        f"{result.reason}",
        f"- tokens: {result.prompt_tokens} prompt, {result.completion_tokens} completion; {result.seconds:.2f} s",
        "", "## Design history", "",
    ]
    for i, a in enumerate(result.attempts, 1):
        lines.append(f"{i}. {describe_attempt(i, a, result.knob_names)[len(f'#{i} '):]}")
        if a.design:
            lines.append(f"   - reasoning: {a.design}")
    lines += ["", "## Final controller", ""]
    if b is not None and b.controller is not None:
        lines += [f"`K(s) = {b.controller}`", "", "```", table, "```"]
    elif any(a.performance is not None for a in result.attempts):
        lines.append("No stable design was found: every measured design above is an unstable loop.")
    else:
        lines.append("No usable controller was produced.")
    for name, path in plots.items():
        lines += ["", f"![{name}]({Path(path).name})"]
    return "\n".join(lines) + "\n"
