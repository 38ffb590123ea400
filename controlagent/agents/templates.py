"""Prompt templates: plain text files in ``prompts/`` with ``$name`` placeholders."""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from string import Template

from controlagent.errors import ControlAgentError


@lru_cache(maxsize=None)
def load(name: str) -> str:
    """Text of the template ``prompts/NAME`` (shipped as package data)."""
    path = resources.files("controlagent.prompts").joinpath(name)
    try:
        return path.read_text(encoding="utf-8").rstrip("\n")
    except FileNotFoundError:
        raise ControlAgentError(f"prompt template {name!r} is missing from the installation") from None


def render(name: str, **values: str) -> str:
    """Fill a template; a placeholder without a value is an error, not a silent gap."""
    try:
        return Template(load(name)).substitute(values)
    except KeyError as exc:
        raise ControlAgentError(f"prompt template {name!r} needs a value for {exc.args[0]!r}") from None
