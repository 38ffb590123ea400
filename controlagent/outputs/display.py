"""How a :class:`~controlagent.Design` and an :class:`~controlagent.Evaluation` show in a notebook.

HTML and Markdown with the same content: the outcome, K(s) and its knobs, the verdict
table (every measured figure, the requirement and PASS/FAIL) and, for a design, one row
per iteration. Numbers have 4 significant digits.
"""

from __future__ import annotations

import html
import math
from typing import Any, ClassVar, Sequence

from controlagent.control.plant import AGENT_CLASSES


def short(x: Any, digits: int = 4, unit: str = "") -> str:
    """A number in ``digits`` significant digits, with ``unit`` after a finite one (the one formatter of outputs).

    None is ``-``, a bool ``yes``/``no``, an infinite number ``inf`` (``-inf``) without
    the unit; anything else shows as ``str``.

    >>> short(71.53999999), short(None), short(float("inf")), short(3)
    ('71.54', '-', 'inf', '3')
    >>> short(71.53999999, unit=" deg"), short(float("inf"), unit=" dB"), short(True)
    ('71.54 deg', 'inf', 'yes')
    """
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, float)) and not math.isfinite(x):
        return "inf" if x > 0 else ("-inf" if x < 0 else "nan")
    if isinstance(x, (int, float)):
        return f"{x:.{digits}g}{unit}"
    return str(x)


def tf_short(r: Any, digits: int = 4) -> str:
    """A transfer function as text with ``digits`` significant digits: ``(0.4853s + 0.9513)/(s)``."""
    from controlagent.control.rational import poly_to_str

    text = f"({poly_to_str(r.num, digits=digits)})/({poly_to_str(r.den, digits=digits)})"
    return text + (f"*exp(-{r.delay:.{digits}g}s)" if getattr(r, "delay", 0) else "")


def knobs(params: dict[str, float]) -> list[tuple[str, str]]:
    """The controller's knobs as (name, value) in 4 significant digits."""
    return [(k, short(v)) for k, v in params.items()]


def iteration_rows(attempts: Sequence[Any], names: Sequence[str]) -> list[tuple[str, ...]]:
    """(#, knobs, stable, PM, Ts, outcome) per iteration."""
    rows = []
    for i, a in enumerate(attempts, 1):
        knob = ", ".join(f"{n}={short(v)}" for n, v in zip(names, a.parameter)) or "-"
        p = a.performance
        if p is None:
            rows.append((str(i), knob, "-", "-", "-", f"rejected: {a.error}"))
            continue
        outcome = "meets every requirement" if a.success else "fails " + ", ".join(
            k.replace("_", " ") for k in (a.assessment.failed if a.assessment else []))
        rows.append((str(i), knob, "yes" if p.stable else "NO", short(p.phase_margin) + " deg",
                     (short(p.settling_time) + " s") if p.settling_time is not None else "-", outcome))
    return rows


# --------------------------------------------------------------------------- generic tables

def _html_table(header: Sequence[str], rows: Sequence[Sequence[str]], verdict_col: int | None = None) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = []
    for row in rows:
        cells = []
        for j, c in enumerate(row):
            style = ""
            if j == verdict_col and c in ("PASS", "FAIL"):
                style = f' style="color:{"#1a7f37" if c == "PASS" else "#cf222e"};font-weight:bold"'
            cells.append(f"<td{style}>{html.escape(c)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    def cell(c: str) -> str:
        return c.replace("|", "\\|")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def metric_rows(perf: Any, verdicts: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(metric, measured, required, PASS/FAIL or empty) per measured figure, 4 significant digits."""
    rows = [
        ("stable", short(perf.stable), "stability"),
        ("phase margin", short(perf.phase_margin, unit=" deg"), "phase_margin"),
        ("gain margin", short(perf.gain_margin, unit=" dB"), "gain_margin"),
        ("gain crossover", short(perf.gain_crossover, unit=" rad/s"), None),
        ("phase crossover", short(perf.phase_crossover, unit=" rad/s"), None),
        ("settling time (2%)", short(perf.settling_time, unit=" s"), "settling_time"),
        ("overshoot", short(perf.overshoot, unit=" %"), "overshoot"),
        ("rise time (10-90%)", short(perf.rise_time, unit=" s"), None),
        ("steady-state error", short(perf.steadystate_error), "steadystate_error"),
    ]
    out = []
    for label, value, key in rows:
        v = verdicts.get(key) if key else None
        out.append((label, value, v.required if v else "", ("PASS" if v.ok else "FAIL") if v else ""))
    return out


VERDICT_HEADER = ("metric", "measured", "required", "verdict")
ITERATION_HEADER = ("#", "knobs", "stable", "PM", "Ts", "outcome")


# --------------------------------------------------------------------------- a design

def _design_parts(d: Any) -> dict[str, Any]:
    outcome = "SUCCESS" if d.success else "NOT MET"
    cls = AGENT_CLASSES.get(d.agent, "")
    who = f"{d.backend} ({d.model}" + (f", adapter {d.adapter}" if d.adapter else "") + ")"
    facts = [f"agent {d.agent} ({cls}), routing {d.routing}", f"{d.protocol} protocol, backend {who}",
             f"{d.iterations} iteration(s), design {short(d.seconds)} s"
             + (f", model load {short(d.load_seconds)} s" if d.load_seconds >= 0.01 else "")
             + (f", routing {short(d.route_seconds)} s" if d.route_seconds >= 0.01 else ""),
             f"tokens: {d.tokens.get('prompt', 0)} prompt, {d.tokens.get('completion', 0)} completion"]
    if d.plant is not None:
        facts.insert(0, f"plant G(s) = {d.plant}")
    if d.requirements is not None:
        facts.insert(1, f"requirements: {d.requirements.describe()}")
    attempts = d.result.attempts if d.result is not None else []
    names = d.result.knob_names if d.result is not None else ()
    return {"outcome": outcome, "reason": d.reason, "facts": facts,
            "controller": str(d.controller) if d.controller is not None else None,
            "knobs": knobs(d.controller.params) if d.controller is not None else [],
            "verdicts": metric_rows(d.metrics, d.verdicts) if d.metrics is not None else [],
            "iterations": iteration_rows(attempts, names)}


class Shown:
    """A result that shows itself as text, HTML and Markdown through this module's ``<kind>_repr/_html/_markdown``."""

    shown_as: ClassVar[str]

    def __repr__(self) -> str:
        return str(globals()[f"{self.shown_as}_repr"](self))

    def _repr_html_(self) -> str:
        return str(globals()[f"{self.shown_as}_html"](self))

    def _repr_markdown_(self) -> str:
        return str(globals()[f"{self.shown_as}_markdown"](self))


def design_html(d: Any) -> str:
    """The HTML a notebook shows for a :class:`~controlagent.Design`."""
    p = _design_parts(d)
    color = "#1a7f37" if d.success else "#cf222e"
    out = [f'<div class="controlagent-design"><p><b style="color:{color}">{p["outcome"]}</b>: '
           f"{html.escape(p['reason'])}</p>",
           "<ul>" + "".join(f"<li>{html.escape(f)}</li>" for f in p["facts"]) + "</ul>"]
    if p["controller"] is not None:
        out.append(f"<p><code>K(s) = {html.escape(p['controller'])}</code></p>")
        out.append("<p>" + ", ".join(f"{html.escape(k)} = {html.escape(v)}" for k, v in p["knobs"]) + "</p>")
    else:
        out.append("<p>No usable controller was produced.</p>")
    if p["verdicts"]:
        out.append(_html_table(VERDICT_HEADER, p["verdicts"], verdict_col=3))
    if p["iterations"]:
        out.append("<details open><summary>iterations</summary>"
                   + _html_table(ITERATION_HEADER, p["iterations"]) + "</details>")
    out.append("</div>")
    return "\n".join(out)


def design_markdown(d: Any) -> str:
    """The Markdown form of :func:`design_html`."""
    p = _design_parts(d)
    out = [f"**{p['outcome']}**: {p['reason']}", "", *(f"- {f}" for f in p["facts"]), ""]
    if p["controller"] is not None:
        out += [f"`K(s) = {p['controller']}`", "", ", ".join(f"{k} = {v}" for k, v in p["knobs"]), ""]
    else:
        out += ["No usable controller was produced.", ""]
    if p["verdicts"]:
        out += [_md_table(VERDICT_HEADER, p["verdicts"]), ""]
    if p["iterations"]:
        out += ["Iterations:", "", _md_table(ITERATION_HEADER, p["iterations"]), ""]
    return "\n".join(out)


def design_repr(d: Any) -> str:
    """A one-line summary, 4 significant digits."""
    m = d.metrics
    perf = f", PM={short(m.phase_margin)} deg, Ts={short(m.settling_time)} s" if m is not None else ""
    k = f", K(s)='{tf_short(d.controller)}'" if d.controller is not None else ""
    return (f"Design(success={d.success}, agent={d.agent}, iterations={d.iterations}{k}{perf}, "
            f"backend={d.backend!r}, protocol={d.protocol!r}, seconds={short(d.seconds)})")


# --------------------------------------------------------------------------- an evaluation

def _evaluation_parts(e: Any) -> dict[str, Any]:
    outcome = ("SUCCESS" if e.success else "FAILED") if e.success is not None else "MEASURED"
    facts = [f"plant G(s) = {e.plant}   [agent {e.plant.agent}: {AGENT_CLASSES.get(e.plant.agent, '')}]"]
    if e.requirements is not None:
        facts.append(f"requirements: {e.requirements.describe()}")
    return {"outcome": outcome, "facts": facts, "controller": str(e.controller), "knobs": knobs(e.controller.params),
            "verdicts": metric_rows(e.metrics, e.verdicts),
            "notes": list(e.metrics.notes)}


def evaluation_html(e: Any) -> str:
    """The HTML a notebook shows for an :class:`~controlagent.Evaluation`."""
    p = _evaluation_parts(e)
    color = {"SUCCESS": "#1a7f37", "FAILED": "#cf222e"}.get(p["outcome"], "#57606a")
    out = [f'<div class="controlagent-evaluation"><p><b style="color:{color}">{p["outcome"]}</b></p>',
           "<ul>" + "".join(f"<li>{html.escape(f)}</li>" for f in p["facts"]) + "</ul>",
           f"<p><code>K(s) = {html.escape(p['controller'])}</code></p>"]
    if p["knobs"]:
        out.append("<p>" + ", ".join(f"{html.escape(k)} = {html.escape(v)}" for k, v in p["knobs"]) + "</p>")
    out.append(_html_table(VERDICT_HEADER, p["verdicts"], verdict_col=3))
    out += [f"<p><i>note: {html.escape(n)}</i></p>" for n in p["notes"]]
    out.append("</div>")
    return "\n".join(out)


def evaluation_markdown(e: Any) -> str:
    """The Markdown form of :func:`evaluation_html`."""
    p = _evaluation_parts(e)
    out = [f"**{p['outcome']}**", "", *(f"- {f}" for f in p["facts"]), "", f"`K(s) = {p['controller']}`", ""]
    if p["knobs"]:
        out += [", ".join(f"{k} = {v}" for k, v in p["knobs"]), ""]
    out += [_md_table(VERDICT_HEADER, p["verdicts"]), ""]
    out += [f"note: {n}" for n in p["notes"]]
    return "\n".join(out)


def evaluation_repr(e: Any) -> str:
    """A one-line summary, 4 significant digits."""
    m = e.metrics
    return (f"Evaluation(success={e.success}, K(s)='{tf_short(e.controller)}', stable={m.stable}, "
            f"PM={short(m.phase_margin)} deg, Ts={short(m.settling_time)} s)")
