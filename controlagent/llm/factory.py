"""Make a chat backend by name: ``make_backend(backend="llamacpp", model=...)``.

Backends are a small plugin registry mapping a name to a constructor that takes an
:class:`~controlagent.config.LLMConfig` (and a trace sink) and returns a
:class:`~controlagent.llm.base.ChatBackend`. The built-in ones are registered as
``"module:function"`` strings so that nothing heavy is imported until a backend is
made. Other packages register theirs at import time, without this package importing
them::

    from controlagent.llm.factory import register_backend
    register_backend("expert", make_expert_backend)

Installed distributions may also advertise backends through the entry-point group
``controlagent.backends`` (name = ``"module:function"``), found on first lookup of an
unknown name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from controlagent.config import ConfigError, LLMConfig, load_config
from controlagent.llm.base import ChatBackend, TraceSink
from controlagent.protocols import DEFAULT, get as get_protocol

BackendConstructor = Callable[[LLMConfig, TraceSink | None], ChatBackend]
ENTRY_POINT_GROUP = "controlagent.backends"

_BACKENDS: dict[str, BackendConstructor | str] = {
    "llamacpp": "controlagent.llm.llamacpp:from_config",
    "openai": "controlagent.llm.openai_http:from_config",
}
_entry_points_loaded = False


def register_backend(name: str, constructor: BackendConstructor | str, *, replace: bool = False) -> None:
    """Make `constructor` available as ``--backend NAME``.

    Parameters
    ----------
    name
        The backend name.
    constructor
        A callable ``(config, trace) -> ChatBackend``, or its ``"module:function"`` path
        (imported on first use).
    replace
        Allow replacing an already registered name.
    """
    if name in _BACKENDS and not replace and _BACKENDS[name] is not constructor:
        raise ConfigError(f"backend {name!r} is already registered")
    _BACKENDS[name] = constructor


def available_backends() -> list[str]:
    """Names of the registered backends."""
    _load_entry_points()
    return sorted(_BACKENDS)


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for point in entry_points(group=ENTRY_POINT_GROUP):
        _BACKENDS.setdefault(point.name, point.value)


def _constructor(name: str) -> BackendConstructor:
    if name not in _BACKENDS:
        _load_entry_points()
    target = _BACKENDS.get(name)
    if target is None:
        raise ConfigError(f"unknown backend {name!r}; available: {', '.join(available_backends())}")
    if isinstance(target, str):
        module, _, attribute = target.partition(":")
        target = getattr(importlib.import_module(module), attribute)
        _BACKENDS[name] = target
    return target


def make_backend(
    backend: str | None = None,
    *,
    model: str | None = None,
    adapter: str | None = None,
    base_url: str | None = None,
    api_key_env: str | None = None,
    config: LLMConfig | None = None,
    trace: TraceSink | None = None,
    **options: Any,
) -> ChatBackend:
    """Make the chat backend that the CLI flags and the config file ask for.

    Each argument left as None falls back to the config file (:func:`load_config`),
    then to the built-in defaults, so a CLI passes its ``--backend``, ``--model``,
    ``--adapter``, ``--base-url`` and ``--api-key-env`` values straight through.

    Parameters
    ----------
    backend
        ``llamacpp``, ``openai`` or a registered plugin name.
    model, adapter, base_url, api_key_env
        See :class:`~controlagent.config.LLMConfig`.
    config
        The config to start from; None reads the config file.
    trace
        Sink receiving a record of every chat call.
    **options
        Any other :class:`~controlagent.config.LLMConfig` field (``n_ctx``, ``seed``...).
    """
    base = config if config is not None else load_config()
    merged = base.with_overrides(
        backend=backend, model=model, adapter=adapter, base_url=base_url, api_key_env=api_key_env, **options
    )
    return _constructor(merged.backend)(merged, trace)


def protocol_adapter(backend: str | None, model: str | None, adapter: str | None, protocol: str) -> str | None:
    """The ``--adapter`` a design passes to its backend in ``protocol``.

    As given when given; on the embedded llama.cpp backend in the paper protocol, the
    registry's paper specialist for that model, or ``"none"`` (the assisted agent was
    trained on prompts with the design table and is never used without it).
    """
    if adapter is not None or get_protocol(protocol).adapter_key == DEFAULT.adapter_key:
        return adapter  # the backend loads the default protocol's adapter itself
    from controlagent.models import chosen_adapter, load_registry

    cfg = load_config().with_overrides(backend=backend, model=model)
    if cfg.backend != "llamacpp":
        return adapter
    registry = load_registry()
    name = cfg.model or registry.default
    if name not in registry.entries:
        return "none"  # a model given by path has no registered specialist
    found = chosen_adapter(None, name, registry, protocol)
    return str(found) if found is not None else "none"
