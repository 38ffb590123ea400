"""`controlagent models ...`: list, verify, locate and add model files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from controlagent.cli.exit_codes import cli_command
from controlagent.errors import ControlAgentError

models_app = typer.Typer(help="Model registry: list, verify, locate and add GGUF models.", no_args_is_help=True)


def _size(size: int) -> str:
    return f"{size / 2**20:.1f} MiB"


@models_app.command("list")
@cli_command
def list_models() -> None:
    """Show the known models: name, kind, size, source and state (* = default)."""
    from controlagent.catalog.config import load_config
    from controlagent.catalog.models import load_registry, package_file, status

    registry = load_registry()
    default = load_config().model or registry.default
    rows = [("", "NAME", "KIND", "SIZE", "SOURCE", "STATE")]
    for entry in sorted(registry.entries.values(), key=lambda e: (e.kind, e.name)):
        kind = entry.kind if entry.kind == "model" else f"adapter({entry.base})"
        rows.append(
            ("*" if entry.name == default else "", entry.name, kind, _size(entry.size), entry.source, status(entry))
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        typer.echo("  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip())
    typer.echo(f"\n* default model. User registry: {registry.user_file}")
    typer.echo("States: verified | present (not yet hashed) | assemble (on first use) | missing | changed")
    for entry in registry.entries.values():
        if entry.license:
            typer.echo(f"\n{entry.name}: licence {entry.license}.")
        if entry.licence_note:
            typer.echo(f"  {entry.licence_note}")
        terms = package_file(entry.licence_file.removeprefix("package:")) if entry.licence_file else None
        if terms is not None and terms.is_file():
            typer.echo(f"  Full terms: {terms}")
        if status(entry) == "missing" and entry.install:
            typer.echo(f"  Not installed: {entry.install}")


@models_app.command("verify")
@cli_command
def verify(
    name: Annotated[
        str | None, typer.Argument(help="Model to check; all present models when omitted.", metavar="NAME")
    ] = None,
) -> None:
    """Hash model files and compare them with the registry; exit 1 on any mismatch."""
    from controlagent.catalog.models import ensure_file, load_registry, status

    registry = load_registry()
    entries = [registry.get(name)] if name else sorted(registry.entries.values(), key=lambda e: e.name)
    failed = False
    for entry in entries:
        state = status(entry)
        if name is None and state in ("missing", "assemble"):
            typer.echo(f"{entry.name}: skipped ({'not installed' if state == 'missing' else 'not assembled yet'})")
            continue
        try:
            path = ensure_file(entry, force=True)
        except ControlAgentError as exc:
            failed = True
            typer.echo(f"{entry.name}: FAILED: {exc}", err=True)
        else:
            typer.echo(f"{entry.name}: ok ({path})")
    if failed:
        raise typer.Exit(1)


@models_app.command("path")
@cli_command
def path(name: Annotated[str, typer.Argument(help="Registry name or GGUF path.", metavar="NAME")]) -> None:
    """Print a model's verified file path (assembling it first when needed)."""
    from controlagent.catalog.models import resolve_model

    typer.echo(str(resolve_model(name).path))


@models_app.command("add")
@cli_command
def add(
    name: Annotated[str, typer.Argument(help="Name to register.", metavar="NAME")],
    file: Annotated[Path, typer.Argument(help="The GGUF file.", metavar="PATH")],
    chat_template: Annotated[
        Path | None, typer.Option("--chat-template", help="Jinja chat template, for GGUF files without one.")
    ] = None,
    adapter_for: Annotated[
        str | None, typer.Option("--adapter-for", help="Register a LoRA adapter for this base model.")
    ] = None,
    replace: Annotated[bool, typer.Option("--replace", help="Overwrite an existing user entry.")] = False,
) -> None:
    """Register your own GGUF model or LoRA adapter (hashed now, checked before each use)."""
    from controlagent.catalog.models import add_model

    entry = add_model(name, file, chat_template=chat_template, adapter_for=adapter_for, replace=replace)
    what = f"adapter for {entry.base}" if entry.base else "model"
    typer.echo(f"added {what} {entry.name}: {_size(entry.size)}, sha256 {entry.sha256}")
