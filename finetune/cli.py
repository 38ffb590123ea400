"""``controlagent finetune``: teacher traces, SFT data, LoRA training, GGUF export.

Heavy libraries (torch, transformers, peft, datasets) are imported inside the commands.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable, Iterable, List, Optional

import typer

from controlagent.cli.exit_codes import cli_command, fail, input_error
from controlagent.protocols import DEFAULT, PAPER

finetune_app = typer.Typer(help="Fine-tune small local models with LoRA on the expert's design traces.",
                           no_args_is_help=True)


def _seeds(text: str) -> list[int]:
    """``--seeds 1000,1001`` as integers (exit 2 with one line otherwise)."""
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        fail(f"--seeds must be comma-separated integers, got {text!r}")


@finetune_app.command("teacher")
@cli_command
def teacher_command(
    seeds: str = typer.Option(..., "--seeds", help="Comma-separated task-generator seeds, e.g. 1000,1001 (never 0, the evaluation set)."),
    out: Path = typer.Option(..., "--out", help="Folder for one run directory per seed."),
    compact: bool = typer.Option(True, "--compact/--full", help="Short design instructions (default) or full ones."),
    types: Optional[str] = typer.Option(None, "--types", help="Comma-separated task types (default all)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="First N tasks of each type."),
    workers: int = typer.Option(1, "--workers"),
    perturb: float = typer.Option(0.4, "--perturb", help="Share of tasks run a second time from a deliberately "
                                  "wrong first bandwidth (not trained on), so traces show recoveries from feedback."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
    protocol: str = typer.Option(DEFAULT.name, "--protocol", help="paper or assisted: the prompts the traces hold."),
    teacher: Optional[str] = typer.Option(None, "--teacher", help="Rule method that answers: expert or stepwise "
                                          "(default: expert when assisted, stepwise when paper)."),
    engineering: int = typer.Option(0, "--engineering", min=0, max=500, help="Also this many random plants of each "
                                    "engineering family per seed (integrators, RHP zeros, resonances, delays, "
                                    "time scales from ms to hours)."),
    tuning: int = typer.Option(0, "--tuning", min=0, max=500, help="Also this many plants of each tuning-benchmark "
                               "family per seed (lag chains, FOPDT/SOPDT, integrating, inverse response, "
                               "resonances; specs from SIMC)."),
) -> None:
    """Run a rule-based teacher on generated tasks and keep its design traces."""
    from controlagent.finetune.data import run_teacher

    from controleval.cli import parse_types

    seed_list = _seeds(seeds)
    _print_runs(lambda: run_teacher(seed_list, out, compact=compact, types=parse_types(types), limit=limit,
                                    workers=workers, perturb=perturb, progress=not quiet, protocol=protocol,
                                    teacher=teacher, engineering=engineering, tuning=tuning))


def _print_runs(make: Callable[[], Iterable[Path]]) -> None:
    """Print each run directory ``make`` writes; a ValueError there is bad input (one line)."""
    try:
        for d in make():
            typer.echo(str(d))
    except ValueError as exc:
        input_error(exc)


@finetune_app.command("collect")
@cli_command
def collect_command(
    seeds: str = typer.Option(..., "--seeds", help="Comma-separated training seeds (never 0, the evaluation set)."),
    out: Path = typer.Option(..., "--out", help="Folder for one run directory per seed."),
    protocol: str = typer.Option(PAPER.name, "--protocol", help="paper or assisted: the prompts the agent reads."),
    backend: Optional[str] = typer.Option(None, "--backend", help="llamacpp (default) or openai."),
    model: Optional[str] = typer.Option(None, "--model", help="Registry name or GGUF path; the served model's name "
                                        "for openai."),
    adapter: Optional[str] = typer.Option(None, "--adapter", help="LoRA adapter (llamacpp; default: the protocol's "
                                          "shipped specialist; 'none' for the bare model)."),
    base_url: Optional[str] = typer.Option(None, "--base-url", help="OpenAI-compatible server root, e.g. "
                                           "http://127.0.0.1:8080/v1."),
    api_key_env: Optional[str] = typer.Option(None, "--api-key-env", help="Name of the variable holding the key."),
    temperature: float = typer.Option(0.7, "--temperature", help="Sampling temperature (> 0 gives varied traces)."),
    trials: int = typer.Option(1, "--trials", min=1, max=100, help="Samples per task."),
    types: Optional[str] = typer.Option(None, "--types", help="Comma-separated task types (default all)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="First N tasks of each type."),
    engineering: int = typer.Option(0, "--engineering", min=0, max=500, help="Also this many random plants of each "
                                    "engineering family per seed."),
    tuning: int = typer.Option(0, "--tuning", min=0, max=500, help="Also this many plants of each tuning-benchmark "
                               "family per seed."),
    compact: Optional[bool] = typer.Option(None, "--compact/--full", help="Prompt variant (default: compact for "
                                           "llama.cpp, full for openai)."),
    workers: int = typer.Option(1, "--workers"),
    batch: Optional[int] = typer.Option(None, "--batch", help="Design loops run together on the embedded model "
                                        "(default 8 there with one worker; 1: one at a time)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
) -> None:
    """Run any agent (the specialist, a larger GGUF, an endpoint) on training tasks and keep its traces.

    ``finetune data`` then keeps the trajectories Python verified, the shortest per task.
    """
    from controleval.cli import parse_types
    from controleval.methods import RunConfig
    from controlagent.finetune.data import run_agent

    seed_list = _seeds(seeds)

    def collect() -> list[Path]:
        config = RunConfig("controlagent", backend=backend, model=model, adapter=adapter, base_url=base_url,
                           api_key_env=api_key_env, temperature=temperature, protocol=protocol,
                           compact=(backend or "llamacpp") == "llamacpp" if compact is None else compact,
                           seed=seed_list[0] if seed_list else 0)
        config.check()
        return run_agent(seed_list, out, config, types=parse_types(types), limit=limit, trials=trials,
                         workers=workers, engineering=engineering, progress=not quiet, batch=batch,
                         tuning=tuning)

    _print_runs(collect)


@finetune_app.command("data")
@cli_command
def data_command(
    runs: List[Path] = typer.Argument(..., help="Run directories (or trace files) to read."),
    out: Path = typer.Option(..., "--out", help="Dataset folder (datasets save_to_disk) plus stats.json."),
    include_failed: bool = typer.Option(False, "--include-failed", help="Keep trajectories that did not succeed."),
    validation: float = typer.Option(0.1, "--validation", help="Fraction of tasks held out."),
    seed: int = typer.Option(0, "--seed", help="Seed of the by-task split."),
    keep: str = typer.Option("shortest", "--keep", help="shortest: per task (and kind of start) only the "
                             "trajectories of the fewest iterations; all: every verified one."),
    balance: Optional[int] = typer.Option(None, "--balance", help="At most N training examples of each kind of "
                                          "move (the steps' labels and directions: slow up, unstable down, PM short beta_b, ...), so "
                                          "rare moves are not drowned."),
    floor: Optional[int] = typer.Option(None, "--floor", help="Repeat the training examples of a kind of move "
                                        "with fewer than N up to N (each at most 4 times), so a rare move is "
                                        "seen about as often as a common one."),
    strict: bool = typer.Option(False, "--strict", help="Stop at the first malformed trace (exit 2) instead of "
                                "skipping it with a warning naming its file and line."),
    force: bool = typer.Option(False, "--force", help="Replace an older dataset at --out (never a folder holding "
                               "other files)."),
) -> None:
    """Build the chat-format SFT dataset from verified design traces of any agent.

    Traces of evaluation tasks (seed 0, the shipped files, the engineering suite) are refused.
    A malformed trace is skipped with a warning naming its file and line (--strict: stops).
    """
    from controlagent.finetune.data import build_dataset

    stats = build_dataset(runs, out, include_failed=include_failed, validation=validation, seed=seed, keep=keep,
                          balance=balance, floor=floor, strict=strict, force=force,
                          warn=lambda line: typer.echo(line, err=True))
    typer.echo(json.dumps({k: stats[k] for k in ("train", "validation")}, indent=2))


@finetune_app.command("train")
@cli_command
def train_command(
    config: Path = typer.Option(..., "--config", help="Recipe TOML."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Override the recipe's step count."),
    out: Optional[Path] = typer.Option(None, "--out", help="Override the recipe's output folder."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="Override the recipe's dataset."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the newest saved state in the output folder "
                                "(checkpoint-N, checkpoint-last of an interrupted run, or final)."),
) -> None:
    """Train a LoRA adapter (CPU by default; a CUDA GPU when there is one)."""
    from controlagent.finetune.train import Recipe, train

    try:
        recipe = Recipe.load(config)
        if max_steps is not None:
            recipe.max_steps = max_steps
        if out is not None:
            recipe.out = os.path.abspath(out)
        if dataset is not None:
            recipe.dataset = os.path.abspath(dataset)
        typer.echo(str(train(recipe, resume=resume)))
    except KeyboardInterrupt:
        typer.echo("interrupted; continue with the same command and --resume", err=True)
        raise typer.Exit(130) from None


@finetune_app.command("export")
@cli_command
def export_command(
    checkpoint: Path = typer.Argument(..., help="A checkpoint folder (…/final or …/checkpoint-N)."),
    out: Path = typer.Option(..., "--out", help="The GGUF adapter file to write."),
    register_as: Optional[str] = typer.Option(None, "--register", help="Register the adapter under this name."),
    replace: bool = typer.Option(False, "--replace", help="Replace an existing user registry entry."),
    dtype: str = typer.Option("f16", "--dtype", help="Tensor type in the file: f16 or f32."),
    force: bool = typer.Option(False, "--force", help="Replace an existing --out file and its provenance file "
                               "(never the checkpoint's own files, its base model or another registered file)."),
) -> None:
    """Write the LoRA as a GGUF adapter for llama.cpp (for --adapter, or llama.cpp's lora_path), with provenance.

    An existing --out is refused unless --force; nothing is written before every check passed.
    """
    from controlagent.finetune.export import export, register, write_provenance
    from controlagent.finetune.export_target import check_register

    if register_as:
        check_register(register_as, replace)
    path = export(checkpoint, out, dtype, force=force, register_as=register_as)
    typer.echo(str(path))
    if register_as:
        register(register_as, path, checkpoint, replace=replace)
        typer.echo(f"registered {register_as}")
    else:
        write_provenance(path.stem, path, checkpoint)


@finetune_app.command("eval")
@cli_command
def eval_command(
    out: Path = typer.Option(..., "--out", help="Folder for the runs (base/, adapter/, ...) and compare.md."),
    adapter: Optional[str] = typer.Option(None, "--adapter", help="Adapter: registry name or GGUF path (default: the "
                                          "shipped agent of the protocol)."),
    model: Optional[str] = typer.Option(None, "--model", help="Base model (default: the registry default)."),
    tasks: str = typer.Option("builtin", "--tasks", help="'builtin' (the evaluation set) or a task directory."),
    types: Optional[str] = typer.Option(None, "--types", help="Comma-separated task types (default all)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N tasks of each type."),
    max_iter: Optional[int] = typer.Option(None, "--max-iter", help="Iteration budget (default: the agents')."),
    workers: int = typer.Option(1, "--workers", help="Parallel worker processes."),
    protocol: str = typer.Option(DEFAULT.name, "--protocol", help="paper or assisted: the protocol base, adapter and "
                                 "the loop references run in."),
    reference: Optional[str] = typer.Option(None, "--reference", help="Methods without an LLM to run alongside "
                                            "(comma-separated; empty for none; default expert,pidtune when "
                                            "assisted, expert,stepwise,hand-rule,pidtune when paper)."),
    skip_base: bool = typer.Option(False, "--skip-base", help="Do not run the untuned base model."),
    record: bool = typer.Option(False, "--record", help="Write the measured scores into the adapter's "
                                "provenance file (NAME.provenance.json beside the GGUF)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
) -> None:
    """Base model vs adapter on the same held-out tasks and prompts; prints the per-type table.

    Each run is an ordinary ``eval run`` directory under OUT, so rerunning resumes it.
    """
    import sys

    from controlagent.finetune.evaluation import eval_plan, run_plan
    from controleval.cli import parse_types

    selected = parse_types(types)
    adapter, plan = eval_plan(protocol, adapter, model, reference=reference, skip_base=skip_base, max_iter=max_iter)
    text = run_plan(plan, tasks, out, types=selected, limit=limit, workers=workers, command=sys.argv,
                    progress=None if quiet else sys.stderr)
    typer.echo(text)
    if record:
        from controlagent.finetune.export import record_scores

        path = record_scores(adapter, {name: out / name for name, _ in plan}, sys.argv, out.name)
        typer.echo(f"scores recorded in {path}")
