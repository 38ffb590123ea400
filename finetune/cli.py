"""``controlagent finetune``: teacher traces, SFT data, LoRA training, GGUF export.

Heavy libraries (torch, transformers, peft, datasets) are imported inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from controlagent.errors import ControlAgentError

finetune_app = typer.Typer(help="Fine-tune small local models with LoRA on the expert's design traces.",
                           no_args_is_help=True)


def _fail(exc: Exception) -> None:
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(2)


@finetune_app.command("teacher")
def teacher_command(
    seeds: str = typer.Option(..., "--seeds", help="Comma-separated task-generator seeds, e.g. 1000,1001 (never 0, the evaluation set)."),
    out: Path = typer.Option(..., "--out", help="Folder for one run directory per seed."),
    compact: bool = typer.Option(True, "--compact/--full", help="Short design instructions (default) or full ones."),
    types: Optional[List[str]] = typer.Option(None, "--type", help="Task types (default all)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="First N tasks of each type."),
    workers: int = typer.Option(1, "--workers"),
) -> None:
    """Run the rule-based expert on generated tasks and keep its design traces."""
    from controlagent.finetune.data import run_teacher

    try:
        seed_list = [int(x) for x in seeds.split(",") if x.strip()]
    except ValueError:
        _fail(ValueError(f"--seeds must be comma-separated integers, got {seeds!r}"))
        return
    try:
        for d in run_teacher(seed_list, out, compact=compact, types=types, limit=limit, workers=workers):
            typer.echo(str(d))
    except (ControlAgentError, ValueError) as exc:
        _fail(exc)


@finetune_app.command("data")
def data_command(
    runs: List[Path] = typer.Argument(..., help="Run directories (or trace files) to read."),
    out: Path = typer.Option(..., "--out", help="Dataset folder (datasets save_to_disk) plus stats.json."),
    include_failed: bool = typer.Option(False, "--include-failed", help="Keep trajectories that did not succeed."),
    validation: float = typer.Option(0.1, "--validation", help="Fraction of tasks held out."),
    seed: int = typer.Option(0, "--seed", help="Seed of the by-task split."),
) -> None:
    """Build the chat-format SFT dataset from design traces."""
    from controlagent.finetune.data import build_dataset

    try:
        stats = build_dataset(runs, out, include_failed=include_failed, validation=validation, seed=seed)
    except ControlAgentError as exc:
        _fail(exc)
    typer.echo(json.dumps({k: stats[k] for k in ("train", "validation")}, indent=2))


@finetune_app.command("train")
def train_command(
    config: Path = typer.Option(..., "--config", help="Recipe TOML."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Override the recipe's step count."),
    out: Optional[Path] = typer.Option(None, "--out", help="Override the recipe's output folder."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="Override the recipe's dataset."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the latest checkpoint in the output folder."),
) -> None:
    """Train a LoRA adapter (CPU by default; a CUDA GPU when there is one)."""
    from controlagent.finetune.train import Recipe, train

    try:
        recipe = Recipe.load(config)
        if max_steps is not None:
            recipe.max_steps = max_steps
        if out is not None:
            recipe.out = str(out.resolve())
        if dataset is not None:
            recipe.dataset = str(dataset.resolve())
        typer.echo(str(train(recipe, resume=resume)))
    except ControlAgentError as exc:
        _fail(exc)


@finetune_app.command("export")
def export_command(
    checkpoint: Path = typer.Argument(..., help="A checkpoint folder (…/final or …/checkpoint-N)."),
    out: Path = typer.Option(..., "--out", help="The GGUF adapter file to write."),
    register_as: Optional[str] = typer.Option(None, "--register", help="Register the adapter under this name."),
    replace: bool = typer.Option(False, "--replace", help="Replace an existing user registry entry."),
) -> None:
    """Write the LoRA as a GGUF adapter for llama.cpp (``--adapter`` / ``lora_path``)."""
    from controlagent.finetune.export import export, register

    try:
        path = export(checkpoint, out)
        typer.echo(str(path))
        if register_as:
            register(register_as, path, checkpoint, replace=replace)
            typer.echo(f"registered {register_as}")
    except ControlAgentError as exc:
        _fail(exc)
