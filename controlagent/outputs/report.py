"""The Markdown report of one design: request, route, history, final controller, plots."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controlagent.agents.loop import DesignResult
from controlagent.agents.router import Route
from controlagent.outputs.display import metric_rows
from controlagent.agents.memory import describe_attempt
from controlagent.control.plant import AGENT_CLASSES, Plant
from controlagent.control.requirements import Requirements, Verdict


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
