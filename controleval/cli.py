"""``controlagent eval``: run, report and compare ControlEval benchmark passes.

Also runnable on its own as ``python -m controleval.cli``. Imports stay light here; the
runner, the methods and matplotlib load inside the commands.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from controlagent.cli import options as opt
from controlagent.cli.exit_codes import cli_command, fail
from controlagent.outputs.files import out_dir_arg, out_file_arg

eval_app = typer.Typer(help="Run the ControlEval benchmark and report its scores.", no_args_is_help=True,
                       add_completion=False)


def parse_types(text: Optional[str]) -> Optional[list[str]]:
    """The task types of ``--types a,b``; None when the flag is absent. An empty list or name is refused."""
    if text is None:
        return None
    names = [t.strip() for t in text.split(",")]
    if not any(names) or not all(names):
        fail(f"--types must name task types separated by commas, got {text!r}")
    return names


_types = parse_types


def _local_llm(method: str, backend: str | None) -> bool:
    """Whether a method runs an in-process llama.cpp model (which gets the compact prompts)."""
    from controlagent.agents.proposers import proposer_kind
    from controleval.methods import get_method

    return get_method(method).llm and proposer_kind(backend).local


@eval_app.command("run")
@cli_command
def run_command(
    out: Path = typer.Option(..., "--out", parser=out_dir_arg, help="Run directory (created, or resumed when it holds the same run)."),
    tasks: str = typer.Option("builtin", "--tasks", help="'builtin', 'engineering', 'tuning' or a directory of "
                       "<type>_data.json files."),
    method: str = typer.Option("controlagent", "--method", help="controlagent, expert, stepwise, hand-rule, pidtune, simc, "
                               "zero-shot, zero-shot-cot, few-shot, few-shot-cot, no-iteration, no-instruction, "
                               "no-python, no-feedback."),
    protocol: opt.Protocol = None,
    backend: opt.Backend = None,
    model: opt.Model = None,
    adapter: opt.Adapter = None,
    base_url: opt.BaseUrl = None,
    api_key_env: opt.ApiKeyEnv = None,
    trials: int = typer.Option(1, "--trials", help="Trials per task (the paper uses 5)."),
    types: Optional[str] = typer.Option(None, "--types", help="Comma-separated task types (default: all present)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N tasks of each type."),
    workers: int = typer.Option(1, "--workers", help="Parallel workers (processes; threads for openai)."),
    batch: Optional[int] = typer.Option(None, "--batch", help="Design loops run together on the embedded model, "
                                        "their answers decoded in one batch (default 8 there with one worker; "
                                        "1: one at a time)."),
    seed: opt.Seed = 0,
    max_iter: opt.MaxIter = None,
    temperature: opt.Temperature = None,
    max_tokens: Optional[int] = typer.Option(None, "--max-tokens", help="Token limit of one answer."),
    compact: opt.Compact = None,
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Run a method on ControlEval tasks; rerun the same command to resume after any interruption."""
    from controleval.methods import RunConfig
    from controleval.runner import load_task_set, run

    try:
        if compact is None:
            compact = _local_llm(method, backend)
        config = RunConfig(method, backend, model, adapter, base_url, api_key_env, max_iter, seed, temperature,
                           max_tokens, compact, protocol=protocol)
        config.check()
        task_set = load_task_set(tasks)
        if task_set.note:
            typer.echo(f"note: {task_set.note}", err=True)
        summary = run(task_set, config, out, trials=trials, types=_types(types), limit=limit, workers=workers,
                      command=sys.argv, progress=None if quiet else sys.stderr, batch=batch)
    except KeyboardInterrupt:
        typer.echo(f"\ninterrupted; rerun the same command to resume {out}", err=True)
        raise typer.Exit(130) from None
    typer.echo(f"{summary.done} row(s) run, {summary.skipped} already done, {summary.total} in all; "
               f"results: {out / 'results.jsonl'}")


@eval_app.command("report")
@cli_command
def report_command(
    runs: List[Path] = typer.Argument(..., help="One or more run directories."),
    out: Optional[Path] = typer.Option(None, "--out", parser=out_file_arg, help="Markdown file (default: RUNDIR/report.md)."),
) -> None:
    """Write a markdown report (paper-style tables, plots beside it) for one or more runs."""
    from controleval.report import write_report

    path = write_report(runs, out, warn=lambda line: typer.echo(f"warning: {line}", err=True))
    typer.echo(f"report: {path}")


@eval_app.command("compare")
@cli_command
def compare_command(
    runs: List[Path] = typer.Argument(..., help="Two or more run directories; differences are to the first."),
    out: Optional[Path] = typer.Option(None, "--out", parser=out_file_arg, help="Markdown file, the bar chart goes "
                                       "beside it as .png (default: RUNDIR/compare.md of the first run)."),
) -> None:
    """Runs side by side: per-type ASR, AgSR, first-design success, iterations, cost; a bar chart."""
    from controleval.compare import write_comparison

    if len(runs) < 2:
        fail("give at least two run directories to compare")
    result = write_comparison(runs, out)
    for line in result.warnings:
        typer.echo(f"warning: {line}", err=True)
    typer.echo(result.text)
    typer.echo(f"comparison: {result.markdown}\nchart: {result.chart}")


if __name__ == "__main__":
    eval_app()
