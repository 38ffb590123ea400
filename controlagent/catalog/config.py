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

import math
import os
import stat
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import tomllib

from controlagent.errors import ControlAgentError

RESPONSE_FORMATS = ("auto", "json_schema", "json_object", "grammar", "none")
#: Largest settings file (config.toml, models.toml, a recipe, a chat template) read.
MAX_SETTINGS_BYTES = 1 << 20
#: Range of ``adapter_scale``: llama.cpp aborts on non-finite scales and huge ones.
MIN_ADAPTER_SCALE, MAX_ADAPTER_SCALE = 0.0, 4.0
#: Longest ``timeout_s`` of one HTTP attempt (one day).
MAX_TIMEOUT_S = 86_400.0


class ConfigError(ControlAgentError):
    """The config file or a backend option is invalid."""


def read_settings_text(path: str | Path, what: str, error: type[Exception] | None = None,
                       limit: int = MAX_SETTINGS_BYTES) -> str:
    """The UTF-8 text of a small settings file, refusing anything that is not a regular file.

    A FIFO, a device (``/dev/zero``) or a directory is refused before it is read (opened
    non-blocking, so a FIFO with no writer cannot hang the call), and so is a file larger
    than `limit` bytes or one that is not UTF-8. Errors are raised as `error` (default
    :class:`ConfigError`) with a one-line message naming `what` and the path.
    """
    error = error or ConfigError
    file = Path(path)
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise error(f"cannot read {what} {file}: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise error(f"{what} {file} is not a regular file")
        if info.st_size > limit:
            raise error(f"{what} {file} has {info.st_size} bytes, more than the {limit} limit")
        with os.fdopen(fd, "rb", closefd=False) as handle:
            data = handle.read(limit + 1)
    except OSError as exc:
        raise error(f"cannot read {what} {file}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > limit:
        raise error(f"{what} {file} has more than {limit} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{what} {file} is not UTF-8 text (byte {exc.start})") from None


def check_adapter_scale(scale: object) -> float:
    """`scale` as a float within [MIN_ADAPTER_SCALE, MAX_ADAPTER_SCALE]; ConfigError otherwise."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) and not hasattr(scale, "__float__"):
        raise ConfigError(f"adapter_scale must be a number, got {type(scale).__name__}")
    try:
        value = float(scale)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise ConfigError("adapter_scale must be a finite number") from None
    if not (math.isfinite(value) and MIN_ADAPTER_SCALE <= value <= MAX_ADAPTER_SCALE):
        raise ConfigError(f"adapter_scale must be a finite number within [{MIN_ADAPTER_SCALE:g}, "
                          f"{MAX_ADAPTER_SCALE:g}], got {value!r}")
    return value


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
    text = read_settings_text(file, "config file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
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
    if config.retries < 0 or config.max_tokens < 1:
        raise ConfigError("retries must be >= 0 and max_tokens >= 1")
    if not (isinstance(config.timeout_s, (int, float)) and math.isfinite(config.timeout_s)
            and 0 < config.timeout_s <= MAX_TIMEOUT_S):
        raise ConfigError(f"timeout_s must be a number of seconds within (0, {MAX_TIMEOUT_S:g}], "
                          f"got {config.timeout_s!r}")
    check_adapter_scale(config.adapter_scale)
    if config.api_key_env is not None and not config.api_key_env.replace("_", "").isalnum():
        raise ConfigError("api_key_env must be the NAME of an environment variable (letters, digits, _)")
    return config
