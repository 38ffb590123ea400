"""The `controlagent` command line: a thin layer that parses, calls the library, prints.

Heavy imports (matplotlib, llama.cpp, torch) happen inside the commands that need them,
so `controlagent --help` starts fast.
"""

from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from controlagent.cli import options as opt
from controlagent.cli.models import models_app
from controlagent.finetune.cli import finetune_app
from controleval.cli import eval_app
from controlagent.cli.exit_codes import cli_command, fail, set_debug
from controlagent.outputs.files import out_dir_arg, prepare_dir

app = typer.Typer(
    help="Design and check feedback controllers with local LLM agents, offline.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(models_app, name="models")
app.add_typer(eval_app, name="eval")
app.add_typer(finetune_app, name="finetune")


def _version(value: bool) -> None:
    if value:
        from controlagent import __version__

        typer.echo(f"controlagent {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit."),
          debug: bool = typer.Option(False, "--debug", help="Show a traceback with an error.")) -> None:
    """Design and check feedback controllers with local LLM agents, offline."""
    set_debug(debug)


def parse_coeffs(text: str, name: str) -> list[float]:
    """Coefficients typed as ``1,2,3``, ``1 2 3`` or ``[1, 2, 3]``."""
    body = text.strip().strip("[]")
    parts = [p for p in re.split(r"[,\s;]+", body) if p]
    try:
        if any("_" in p for p in parts):
            raise ValueError(text)
        return [float(p) for p in parts]
    except ValueError:
        fail(f"{name} must be a list of numbers like 1,2,3; got {text!r}")


@app.command()
@cli_command
def evaluate(
    plant: Annotated[str, typer.Argument(help='Plant, e.g. "19.95/(s+0.3897)", "num=[1] den=[1 2] delay=0.1" or JSON.')],
    pm: opt.Pm,
    ts: opt.Ts,
    omega_l: Optional[float] = typer.Option(None, "--omega-l", help="Loop-shaping crossover target omega_L (rad/s)."),
    beta_b: Optional[float] = typer.Option(None, "--beta-b", help="Integral boost shape beta_b (>= 0)."),
    beta_l: Optional[float] = typer.Option(None, "--beta-l", help="Lead ratio beta_l (>= 1); adds the lead term."),
    num: Optional[str] = typer.Option(None, "--num", help="Your own controller numerator, e.g. 1,2 (instead of the knobs)."),
    den: Optional[str] = typer.Option(None, "--den", help="Your own controller denominator, e.g. 1,0."),
    sse: opt.Sse = None,
    gm: opt.Gm = None,
    overshoot: opt.Overshoot = None,
    pade_order: int = typer.Option(5, "--pade-order", min=1, max=8,
                                   help="Padé order of a delay, for the reported closed-loop poles only."),
    plot: Optional[Path] = typer.Option(None, "--plot", parser=out_dir_arg, help="Write bode.png and step.png into this directory."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Evaluate one controller on a plant against requirements (the Python computation agent)."""
    from controlagent.api import evaluate as run_eval
    from controlagent.control.requirements import requirements
    from controlagent.control.loopshape import Controller, loop_shaping
    from controlagent.control.plant import parse_plant
    from controlagent.outputs.report import metrics_table

    g, req = parse_plant(plant), requirements(pm, ts, sse, gm, overshoot)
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
    result = run_eval(g, k, req, pade_order=pade_order)
    perf = result.metrics
    plots = result.save_plots(plot) if plot is not None else {}
    if as_json:
        typer.echo(json.dumps({**result.to_dict(), "plots": plots}, indent=2))
    else:
        from controlagent.control.plant import AGENT_CLASSES

        typer.echo(f"plant      G(s) = {g}   [agent {g.agent}: {AGENT_CLASSES[g.agent]}]")
        typer.echo(f"controller K(s) = {k}")
        if k.params:
            typer.echo("           " + ", ".join(f"{n} = {v:.6g}" for n, v in k.params.items()))
        typer.echo("")
        typer.echo(metrics_table(perf, result.verdicts))
        for note in perf.notes:
            typer.echo(f"note: {note}")
        if g.delay:
            typer.echo(f"note: margins, stability and time figures use the exact delay; the poles listed are "
                       f"those of a Padé-{pade_order} model")
        typer.echo("")
        typer.echo("SUCCESS: every requirement holds." if result.success else
                   "FAILED: " + " ".join(v.message for v in result.verdicts.values() if not v.ok))
        for name, p in plots.items():
            typer.echo(f"{name} plot: {p}")
    raise typer.Exit(0 if result.success else 1)


@app.command()
@cli_command
def design(
    plant: Annotated[str, typer.Argument(help='Plant, e.g. "19.95/(s+0.3897)" (same syntax as evaluate).')],
    pm: opt.Pm,
    ts: opt.Ts,
    sse: opt.Sse = None,
    gm: opt.Gm = None,
    overshoot: opt.Overshoot = None,
    backend: opt.Backend = None,
    model: opt.Model = None,
    adapter: opt.Adapter = None,
    base_url: opt.BaseUrl = None,
    api_key_env: opt.ApiKeyEnv = None,
    max_iter: opt.MaxIter = None,
    seed: opt.Seed = 0,
    temperature: opt.Temperature = None,
    compact: opt.Compact = None,
    protocol: opt.Protocol = None,
    route: Optional[str] = typer.Option(None, "--route", metavar="computed|llm",
                                        help="Route by the class computed from the plant (default for the embedded "
                                             "model and the rules) or ask the LLM too (default for HTTP models)."),
    trust_router: bool = typer.Option(False, "--trust-router",
                                      help="Use the LLM's routing even when it disagrees with the computed class "
                                           "(implies --route llm)."),
    out: Path = typer.Option(Path("design-out"), "--out", parser=out_dir_arg,
                             help="Folder for report.md, trace.jsonl, bode.png, step.png."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object at the end (progress goes to stderr)."),
) -> None:
    """Design a controller with an LLM agent (or the expert engineer), verified by Python."""
    from controlagent.api import run
    from controlagent.outputs.report import metrics_table
    from controlagent.request import backend_choice, design_request

    say = (lambda m: typer.echo(m, err=True)) if as_json else typer.echo
    request = design_request(plant, pm=pm, ts=ts, sse=sse, gm=gm, overshoot=overshoot, max_iter=max_iter, seed=seed,
                             temperature=temperature, compact=compact, route=route, trust_router=trust_router)
    choice = backend_choice(backend, protocol=protocol, model=model, adapter=adapter, base_url=base_url,
                            api_key_env=api_key_env)
    d = run(request, choice, out=out, progress=say)
    if as_json:
        typer.echo(json.dumps(d.to_dict(), indent=2))
    else:
        typer.echo("")
        if d.controller is not None:
            typer.echo(f"controller K(s) = {d.controller}")
            typer.echo("           " + ", ".join(f"{n} = {v:.6g}" for n, v in d.controller.params.items()))
            typer.echo("")
            typer.echo(metrics_table(d.metrics, d.verdicts))
        typer.echo("")
        typer.echo(("SUCCESS: " if d.success else "NOT MET: ") + d.reason)
        typer.echo(f"report: {d.report}   trace: {d.trace}")
        typer.echo(f"time: design {d.seconds:.2f} s ({d.iterations} iteration(s))"
                   + (f", model load {d.load_seconds:.2f} s" if d.load_seconds >= 0.005 else "")
                   + (f", routing {d.route_seconds:.2f} s" if d.routing == "llm" else ""))
    raise typer.Exit(0 if d.success else 1)


#: Widest terminal the help text is laid out for (a huge COLUMNS made the help renderer hang).
MAX_COLUMNS = 500


def clamp_columns(environ: dict[str, str] | None = None) -> None:
    """Bound ``COLUMNS`` (and ``LINES``) to what a terminal can be, before the help renderer reads them."""
    env = os.environ if environ is None else environ
    for name, high in (("COLUMNS", MAX_COLUMNS), ("LINES", 10_000)):
        text = env.get(name)
        if text is None:
            continue
        try:
            value = int(text.strip())
        except ValueError:
            del env[name]
            continue
        env[name] = str(min(max(value, 20), high))


def main() -> None:
    """Console-script entry point (a full or closed stdout, e.g. ``> /dev/full``, exits 2 without a traceback)."""
    clamp_columns()
    try:
        try:
            app()
        finally:
            sys.stdout.flush()
    except OSError as exc:
        try:  # later flushes at shutdown must not fail again
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        try:
            print(f"error: cannot write the output: {exc.strerror or exc}", file=sys.stderr)
        except (OSError, ValueError):
            pass
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
