"""User settings: where controlagent keeps its files, and the LLM defaults from config.toml.

Locations (each overridable by an environment variable):

* config folder: ``$CONTROLAGENT_HOME``, else ``$XDG_CONFIG_HOME/controlagent``, else
  ``~/.config/controlagent``; it holds the user model registry ``models.toml``;
* config file: ``$CONTROLAGENT_CONFIG``, else ``config.toml`` in the config folder;
* cache folder: ``$CONTROLAGENT_CACHE``, else ``$XDG_CACHE_HOME/controlagent``, else
  ``~/.cache/controlagent``; assembled models go to its ``models/`` folder.

The config file has one table, ``[llm]``, whose keys are the fields of :class:`LLMConfig`;
other tables are left to other parts of controlagent.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import tomllib

from controlagent.errors import ControlAgentError

RESPONSE_FORMATS = ("auto", "json_schema", "json_object", "grammar", "none")


class ConfigError(ControlAgentError):
    """The config file or a backend option is invalid."""


def config_dir() -> Path:
    """The folder for user settings and the user model registry."""
    if os.environ.get("CONTROLAGENT_HOME"):
        return Path(os.environ["CONTROLAGENT_HOME"]).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config"
    return Path(base).expanduser() / "controlagent"


def config_file() -> Path:
    """The config file path (it need not exist)."""
    if os.environ.get("CONTROLAGENT_CONFIG"):
        return Path(os.environ["CONTROLAGENT_CONFIG"]).expanduser()
    return config_dir() / "config.toml"


def cache_dir() -> Path:
    """The folder for assembled model files and the verification record."""
    if os.environ.get("CONTROLAGENT_CACHE"):
        return Path(os.environ["CONTROLAGENT_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "controlagent"


@dataclass(frozen=True)
class LLMConfig:
    """Defaults for making a chat backend; every field can be set in ``[llm]``.

    Attributes
    ----------
    backend
        ``llamacpp`` (in-process), ``openai`` (OpenAI-compatible HTTP) or a plugin name.
    model
        Registry name or GGUF path (llamacpp), or the model name sent to the server
        (openai). None means the registry default.
    adapter, adapter_scale
        LoRA adapter (registry name or path) and its scale, llamacpp only.
    base_url, api_key_env
        Server URL (e.g. ``http://127.0.0.1:8080/v1``) and the *name* of the environment
        variable holding the API key, openai only.
    n_ctx, n_threads
        llama.cpp context length and threads (None: physical cores).
    temperature, seed, max_tokens
        Sampling defaults for chat calls.
    timeout_s, retries
        HTTP timeout per attempt and retries on 429/5xx/connection errors.
    response_format
        How the HTTP backend asks for JSON: ``auto``, ``json_schema`` (OpenAI),
        ``json_object`` (llama.cpp servers), ``grammar`` (send our GBNF) or ``none``.
    """

    backend: str = "llamacpp"
    model: str | None = None
    adapter: str | None = None
    adapter_scale: float = 1.0
    base_url: str | None = None
    api_key_env: str | None = None
    n_ctx: int = 4096
    n_threads: int | None = None
    temperature: float = 0.2
    seed: int = 0
    max_tokens: int = 512
    timeout_s: float = 120.0
    retries: int = 3
    response_format: str = "auto"

    def with_overrides(self, **overrides: Any) -> LLMConfig:
        """A copy with the non-None `overrides` applied (CLI flags over the file)."""
        given = {key: value for key, value in overrides.items() if value is not None}
        unknown = set(given) - {f.name for f in fields(self)}
        if unknown:
            raise ConfigError(f"unknown LLM option(s): {', '.join(sorted(unknown))}")
        return _checked(replace(self, **given))


_TYPES: dict[str, tuple[type, ...]] = {
    "backend": (str,),
    "model": (str,),
    "adapter": (str,),
    "adapter_scale": (int, float),
    "base_url": (str,),
    "api_key_env": (str,),
    "n_ctx": (int,),
    "n_threads": (int,),
    "temperature": (int, float),
    "seed": (int,),
    "max_tokens": (int,),
    "timeout_s": (int, float),
    "retries": (int,),
    "response_format": (str,),
}


def load_config(path: str | Path | None = None) -> LLMConfig:
    """Read the ``[llm]`` table of the config file into an :class:`LLMConfig`.

    Parameters
    ----------
    path
        The file to read; None means :func:`config_file`. A missing file at the default
        location gives the built-in defaults; a missing file that was named explicitly
        (argument or ``$CONTROLAGENT_CONFIG``) is an error.
    """
    explicit = path is not None or bool(os.environ.get("CONTROLAGENT_CONFIG"))
    file = Path(path).expanduser() if path is not None else config_file()
    if not file.exists():
        if explicit:
            raise ConfigError(f"config file {file} does not exist")
        return LLMConfig()
    try:
        data = tomllib.loads(file.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read config file {file}: {exc}") from None
    table = data.get("llm", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{file}: [llm] must be a table")
    unknown = set(table) - set(_TYPES)
    if unknown:
        raise ConfigError(f"{file}: unknown key(s) in [llm]: {', '.join(sorted(unknown))}; known: {', '.join(_TYPES)}")
    for key, value in table.items():
        if isinstance(value, bool) or not isinstance(value, _TYPES[key]):
            raise ConfigError(f"{file}: [llm].{key} has the wrong type ({type(value).__name__})")
    return _checked(LLMConfig(**table))


def _checked(config: LLMConfig) -> LLMConfig:
    """Reject option values that no backend could use."""
    if config.response_format not in RESPONSE_FORMATS:
        raise ConfigError(
            f"response_format must be one of {', '.join(RESPONSE_FORMATS)}, got {config.response_format!r}"
        )
    if config.n_ctx < 256:
        raise ConfigError(f"n_ctx must be at least 256, got {config.n_ctx}")
    if config.n_threads is not None and config.n_threads < 1:
        raise ConfigError(f"n_threads must be positive, got {config.n_threads}")
    if config.retries < 0 or config.timeout_s <= 0 or config.max_tokens < 1:
        raise ConfigError("retries must be >= 0, timeout_s > 0 and max_tokens >= 1")
    if config.api_key_env is not None and not config.api_key_env.replace("_", "").isalnum():
        raise ConfigError("api_key_env must be the NAME of an environment variable (letters, digits, _)")
    return config
