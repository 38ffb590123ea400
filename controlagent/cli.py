"""The `controlagent` command line: a thin layer that parses, calls the library, prints.

Heavy imports (matplotlib, llama.cpp, torch) happen inside the commands that need them,
so `controlagent --help` starts fast.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from controlagent.cli_models import models_app
from controlagent.finetune.cli import finetune_app
from controleval.cli import eval_app
from controlagent.cli_errors import cli_command, set_debug
from controlagent.errors import ControlAgentError
from controlagent.limits import MAX_ITERATIONS
from controlagent.outputs import out_dir_arg, prepare_dir, write_text

app = typer.Typer(
    help="Design and check feedback controllers with local LLM agents, offline.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(models_app, name="models")
app.add_typer(eval_app, name="eval")
app.add_typer(finetune_app, name="finetune")


@app.callback()
def _options(debug: bool = typer.Option(False, "--debug", help="Show a traceback with an error.")) -> None:
    """Design and check feedback controllers with local LLM agents, offline."""
    set_debug(debug)


PmOption = Annotated[float, typer.Option("--pm", help="Minimum phase margin (deg).")]
TsOption = Annotated[str, typer.Option("--ts", help="Settling-time window MIN:MAX (s).")]
SseOption = Annotated[Optional[float], typer.Option("--sse", help="Maximum steady-state error for a unit step.")]
GmOption = Annotated[Optional[float], typer.Option("--gm", help="Minimum gain margin (dB).")]
OvershootOption = Annotated[Optional[float], typer.Option("--overshoot", help="Maximum overshoot (%).")]


def parse_request(plant: str, pm: float, ts: str, sse: float | None, gm: float | None,
                  overshoot: float | None) -> tuple[Any, Any]:
    """Plant and requirements from the shared command-line options (raises ControlAgentError)."""
    from controlagent.plant import parse_plant
    from controlagent.requirements import Requirements, parse_ts_window

    lo, hi = parse_ts_window(ts)
    return parse_plant(plant), Requirements(pm, lo, hi, sse, gm, overshoot)


def fail(message: str, code: int = 2) -> None:
    """Print a user-facing error to stderr and exit without a traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def parse_coeffs(text: str, name: str) -> list[float]:
    """Coefficients typed as ``1,2,3``, ``1 2 3`` or ``[1, 2, 3]``."""
    body = text.strip().strip("[]")
    parts = [p for p in re.split(r"[,\s;]+", body) if p]
    try:
        return [float(p) for p in parts]
    except ValueError:
        fail(f"{name} must be a list of numbers like 1,2,3; got {text!r}")
        raise


def _fmt(x: Any, unit: str = "", digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{digits}g}{unit}"


def render_table(perf: Any, assessment: Any) -> str:
    """Readable metrics table: measured value, requirement, verdict."""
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
    lines = [f"{'metric':<20} {'measured':>18}  {'required':<22} verdict", "-" * 72]
    for label, value, key in rows:
        v = assessment.verdicts.get(key) if key else None
        req = v.required if v else ""
        verdict = ("PASS" if v.ok else "FAIL") if v else ""
        lines.append(f"{label:<20} {value:>18}  {req:<22} {verdict}")
    return "\n".join(lines)


@app.command()
@cli_command
def evaluate(
    plant: Annotated[str, typer.Argument(help='Plant, e.g. "19.95/(s+0.3897)", "num=[1] den=[1 2] delay=0.1" or JSON.')],
    pm: PmOption,
    ts: TsOption,
    omega_l: Optional[float] = typer.Option(None, "--omega-l", help="Loop-shaping crossover target omega_L (rad/s)."),
    beta_b: Optional[float] = typer.Option(None, "--beta-b", help="Integral boost shape beta_b (>= 0)."),
    beta_l: Optional[float] = typer.Option(None, "--beta-l", help="Lead ratio beta_l (>= 1); adds the lead term."),
    num: Optional[str] = typer.Option(None, "--num", help="Your own controller numerator, e.g. 1,2 (instead of the knobs)."),
    den: Optional[str] = typer.Option(None, "--den", help="Your own controller denominator, e.g. 1,0."),
    sse: SseOption = None,
    gm: GmOption = None,
    overshoot: OvershootOption = None,
    pade_order: int = typer.Option(5, "--pade-order", min=1, max=12, help="Padé order for a delay in the time domain."),
    plot: Optional[Path] = typer.Option(None, "--plot", parser=out_dir_arg, help="Write bode.png and step.png into this directory."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Evaluate one controller on a plant against requirements (the Python computation agent)."""
    from controlagent.analysis import evaluate as run_eval
    from controlagent.loopshape import Controller, loop_shaping
    from controlagent.requirements import assess

    try:
        g, req = parse_request(plant, pm, ts, sse, gm, overshoot)
        if plot is not None:
            prepare_dir(plot, "--plot directory")
        if num is not None or den is not None:
            if num is None or den is None:
                fail("give both --num and --den for your own controller")
            if omega_l is not None or beta_b is not None or beta_l is not None:
                fail("give either the loop-shaping knobs (--omega-l/--beta-b/--beta-l) or --num/--den, not both")
            k = Controller.from_coeffs(parse_coeffs(num, "--num"), parse_coeffs(den, "--den"))
        else:
            if omega_l is None or beta_b is None:
                fail("give --omega-l and --beta-b (and --beta-l for a lead), or your own --num/--den")
            k = loop_shaping(g, omega_l, beta_b, beta_l)
        perf = run_eval(g, k, pade_order=pade_order)
        result = assess(perf, req)
    except ControlAgentError as exc:
        fail(str(exc))
        return
    plots = {}
    if plot is not None:
        from controlagent.plots import design_plots

        plots = {name: str(p) for name, p in design_plots(g, k, perf, plot, req).items()}
    if as_json:
        out = {"success": result.success, "agent": g.agent, "plant": g.to_dict(),
               "controller": {**k.to_dict(), "params": k.params}, "metrics": perf.to_dict(),
               "verdicts": result.to_dict(), "requirements": req.to_dict(), "plots": plots}
        typer.echo(json.dumps(out, indent=2))
    else:
        from controlagent.plant import AGENT_CLASSES

        typer.echo(f"plant      G(s) = {g}   [agent {g.agent}: {AGENT_CLASSES[g.agent]}]")
        typer.echo(f"controller K(s) = {k}")
        if k.params:
            typer.echo("           " + ", ".join(f"{n} = {v:.6g}" for n, v in k.params.items()))
        typer.echo("")
        typer.echo(render_table(perf, result))
        for note in perf.notes:
            typer.echo(f"note: {note}")
        if g.delay:
            typer.echo(f"note: time response uses a Padé-{pade_order} delay model; margins use the exact delay")
        typer.echo("")
        typer.echo("SUCCESS: every requirement holds." if result.success else
                   "FAILED: " + result.feedback())
        for name, p in plots.items():
            typer.echo(f"{name} plot: {p}")
    raise typer.Exit(0 if result.success else 1)


@app.command()
@cli_command
def design(
    plant: Annotated[str, typer.Argument(help='Plant, e.g. "19.95/(s+0.3897)" (same syntax as evaluate).')],
    pm: PmOption,
    ts: TsOption,
    sse: SseOption = None,
    gm: GmOption = None,
    overshoot: OvershootOption = None,
    backend: Optional[str] = typer.Option(None, "--backend", help="llamacpp | openai | expert (default: config, else llamacpp)."),
    model: Optional[str] = typer.Option(None, "--model", help="Registry name or GGUF path (default: the embedded model)."),
    adapter: Optional[str] = typer.Option(None, "--adapter", help="LoRA adapter: registry name or GGUF path "
                                           "(default: the shipped agent on its base model; 'none' for the bare model)."),
    base_url: Optional[str] = typer.Option(None, "--base-url", help="OpenAI-compatible server URL (openai backend)."),
    api_key_env: Optional[str] = typer.Option(None, "--api-key-env", help="Name of the env variable holding the API key."),
    max_iter: Optional[int] = typer.Option(None, "--max-iter", min=1, max=MAX_ITERATIONS, help="Iteration budget (default: the agent's, 10/20/30)."),
    seed: int = typer.Option(0, "--seed", help="Sampling seed."),
    temperature: Optional[float] = typer.Option(None, "--temperature", help="Sampling temperature."),
    compact: Optional[bool] = typer.Option(None, "--compact/--full", help="Short prompts (default for local llama.cpp "
                                           "models and the shipped agent) or the full ones (default for HTTP models)."),
    trust_router: bool = typer.Option(False, "--trust-router", help="Use the LLM's routing even when it disagrees with the computed class."),
    out: Path = typer.Option(Path("design-out"), "--out", parser=out_dir_arg, help="Folder for report.md, trace.jsonl, bode.png, step.png."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object at the end (progress goes to stderr)."),
) -> None:
    """Design a controller with an LLM agent (or the expert engineer), verified by Python."""
    from controlagent.agents.loop import LoopOptions, run_design
    from controlagent.agents.router import route as route_plant
    from controlagent.agents.specs import AGENTS
    from controlagent.llm.base import check_sampling
    from controlagent.analysis import evaluate as run_eval
    from controlagent.memory import describe_attempt
    from controlagent.plant import AGENT_CLASSES
    from controlagent.requirements import assess
    from controlagent.trace import TraceWriter

    try:
        g, req = parse_request(plant, pm, ts, sse, gm, overshoot)
        check_sampling(temperature=temperature, seed=seed)
        prepare_dir(out, "--out directory")
    except ControlAgentError as exc:
        fail(str(exc))
        return
    say = (lambda m: typer.echo(m, err=True)) if as_json else typer.echo
    try:
        if (backend or "").lower() == "expert":
            from controlagent.agents.proposers import ExpertProposer

            proposer, chat = ExpertProposer(), None
        else:
            from controlagent.agents.proposers import ChatProposer
            from controlagent.llm.factory import make_backend

            say("loading model ...")
            chat = make_backend(backend, model=model, adapter=adapter, base_url=base_url, api_key_env=api_key_env)
            proposer = ChatProposer(chat, adapter)
        rt = route_plant(g, req, chat, trust_llm=trust_router, seed=seed)
    except ControlAgentError as exc:
        fail(str(exc))
        return
    if not rt.agreed:
        say(f"router: the LLM chose agent {rt.llm_agent}, the plant is class {rt.computed_agent}; using {rt.agent}")
    spec = AGENTS[rt.agent]
    say(f"agent {spec.number} ({AGENT_CLASSES[spec.number]}), budget {max_iter or spec.budget}, backend "
        f"{proposer.backend} ({proposer.model})")
    trace_path = out / "trace.jsonl"
    trace_path.unlink(missing_ok=True)

    def progress(k: int, attempt) -> None:
        say(describe_attempt(k, attempt, spec.knob_names))

    if compact is None:
        compact = proposer.backend == "llamacpp"
    options = LoopOptions(max_iter=max_iter, compact=compact, seed=seed, temperature=temperature)
    with TraceWriter(trace_path) as tw:
        tw.write("route", task=None, plant=g.to_dict(), requirements=req.to_dict(), backend=proposer.backend,
                 model=proposer.model, **rt.to_dict())
        result = run_design(g, req, proposer, spec, options, trace=tw, on_iteration=progress)
    if chat is not None:
        chat.close()
    best = result.best
    plots: dict[str, str] = {}
    table = ""
    if best is not None and best.controller is not None:
        from controlagent.plots import design_plots

        perf = run_eval(g, best.controller)
        table = render_table(perf, assess(perf, req))
        plots = {name: str(p) for name, p in design_plots(g, best.controller, perf, out, req).items()}
    from controlagent.report import design_report

    write_text(out / "report.md", design_report(g, req, rt, result, proposer.backend, proposer.model,
                                                proposer.adapter, table, plots))
    if as_json:
        payload = {**result.to_dict(), "route": rt.to_dict(), "trace": str(trace_path),
                   "report": str(out / "report.md"), "plots": plots}
        typer.echo(json.dumps(payload, indent=2))
    else:
        typer.echo("")
        if best is not None and best.controller is not None:
            typer.echo(f"controller K(s) = {best.controller}")
            typer.echo("           " + ", ".join(f"{n} = {v:.6g}" for n, v in best.controller.params.items()))
            typer.echo("")
            typer.echo(table)
        typer.echo("")
        typer.echo(("SUCCESS: " if result.success else "NOT MET: ") + result.reason)
        typer.echo(f"report: {out / 'report.md'}   trace: {trace_path}")
    raise typer.Exit(0 if result.success else 1)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
