"""Make a chat backend by name: ``make_backend(backend="llamacpp", model=...)``; the one registry of backends.

Backends are a small plugin registry mapping a name to a constructor that takes an
:class:`~controlagent.catalog.config.LLMConfig` (and a trace sink) and returns a
:class:`~controlagent.llm.base.ChatBackend`, with a :class:`BackendInfo` saying which
options it takes and where it runs. The built-in ones are registered as
``"module:function"`` strings so that nothing heavy is imported until a backend is
made. Other packages register theirs at import time, without this package importing
them::

    from controlagent.llm.factory import register_backend
    register_backend("my-server", make_my_backend)

The rule-based engineers (``expert``, ``stepwise``, ``hand-rule``) are registered here
too, with ``BackendInfo(rule=True)``: their target is the rule function that answers a
design step, ``(agent, plant, requirements, history) -> Proposal``, which
:mod:`controlagent.agents.proposers` wraps; they make no chat backend.

Installed distributions may also advertise backends through the entry-point group
``controlagent.backends`` (name = ``"module:function"``), found on first lookup of an
unknown name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

from controlagent.catalog.config import ConfigError, LLMConfig, load_config
from controlagent.llm.base import ChatBackend, TraceSink
from controlagent.protocols import DEFAULT, NAMES, PAPER, get as get_protocol

BackendConstructor = Callable[[LLMConfig, TraceSink | None], ChatBackend]
ENTRY_POINT_GROUP = "controlagent.backends"

#: The options a design may pass to a backend (``perturb`` only to a rule: its teacher's off-target starts).
CHAT_OPTIONS = frozenset({"model", "adapter", "base_url", "api_key_env", "n_threads"})


@dataclass(frozen=True)
class BackendInfo:
    """What the registry knows of a backend besides its constructor.

    Attributes
    ----------
    options : frozenset of str
        The options it uses, of ``model``, ``adapter``, ``base_url``, ``api_key_env``,
        ``n_threads`` and ``perturb``; any other one given is refused. A plugin takes
        every chat option.
    local : bool
        It loads a model into this process.
    threads : bool
        Parallel workers may share one process as threads (an HTTP client waits on the
        network); otherwise each worker is a process of its own.
    remote : bool
        It talks to a server at ``base_url``.
    rule : bool
        It answers by rule with no language model; its target is the rule function.
    protocols : tuple of str
        The protocols it runs in.
    summary : str
        One line on what it is (the benchmark lists the rules as methods with it).
    """

    options: frozenset[str] = CHAT_OPTIONS
    local: bool = False
    threads: bool = False
    remote: bool = False
    rule: bool = False
    protocols: tuple[str, ...] = NAMES
    summary: str = ""


_RULE_OPTIONS = frozenset({"perturb"})
_BACKENDS: dict[str, BackendConstructor | str] = {}
_INFO: dict[str, BackendInfo] = {}
_entry_points_loaded = False


def register_backend(name: str, constructor: BackendConstructor | str, *, replace: bool = False,
                     info: BackendInfo | None = None) -> None:
    """Make `constructor` available as ``--backend NAME``.

    Parameters
    ----------
    name
        The backend name.
    constructor
        A callable ``(config, trace) -> ChatBackend``, or its ``"module:function"`` path
        (imported on first use); for a rule (``info.rule``), the rule function
        ``(agent, plant, requirements, history, budget) -> Proposal`` (``budget``: the loop's iterations).
    replace
        Allow replacing an already registered name.
    info
        Its options, protocols and kind; default: a chat backend taking every chat option.
    """
    if name in _BACKENDS and not replace and _BACKENDS[name] is not constructor:
        raise ConfigError(f"backend {name!r} is already registered")
    _BACKENDS[name] = constructor
    _INFO[name] = info if info is not None else BackendInfo()


def backend_info(name: str) -> BackendInfo:
    """The registered :class:`BackendInfo` of backend ``name`` (a plugin's default when it gave none).

    >>> backend_info("stepwise").protocols, backend_info("llamacpp").local
    (('paper',), True)
    """
    _constructor(name)  # refuses an unknown name, loads an entry point
    return _INFO.get(name, BackendInfo())


def registered() -> dict[str, BackendInfo]:
    """Every backend registered so far and its info, in the order of registration (entry points not loaded)."""
    return {name: _INFO.get(name, BackendInfo()) for name in _BACKENDS}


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
        _INFO.setdefault(point.name, BackendInfo())


def _constructor(name: str) -> Callable[..., Any]:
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


def backend_target(name: str) -> Callable[..., Any]:
    """The callable registered for backend ``name``, imported on first use: a chat constructor or a rule function."""
    return _constructor(name)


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
        See :class:`~controlagent.catalog.config.LLMConfig`.
    config
        The config to start from; None reads the config file.
    trace
        Sink receiving a record of every chat call.
    **options
        Any other :class:`~controlagent.catalog.config.LLMConfig` field (``n_ctx``, ``seed``...).
    """
    base = config if config is not None else load_config()
    merged = base.with_overrides(
        backend=backend, model=model, adapter=adapter, base_url=base_url, api_key_env=api_key_env, **options
    )
    if _INFO.get(merged.backend, BackendInfo()).rule:
        raise ConfigError(f"backend {merged.backend!r} is a rule with no language model; it makes no chat backend")
    return _constructor(merged.backend)(merged, trace)


register_backend("llamacpp", "controlagent.llm.llamacpp:from_config",
                 info=BackendInfo(frozenset({"model", "adapter", "n_threads"}), local=True))
register_backend("openai", "controlagent.llm.openai_http:from_config",
                 info=BackendInfo(frozenset({"model", "base_url", "api_key_env"}), threads=True, remote=True))
register_backend("expert", "controlagent.agents.expert:propose",
                 info=BackendInfo(_RULE_OPTIONS, rule=True, summary="the rule-based expert engineer through the same loop"))
register_backend("stepwise", "controlagent.agents.rules:stepwise",
                 info=BackendInfo(_RULE_OPTIONS, rule=True, protocols=(PAPER.name,),
                                  summary="the paper-protocol teacher: steps a small model can compute"))
register_backend("hand-rule", "controlagent.agents.rules:hand_rule",
                 info=BackendInfo(_RULE_OPTIONS, rule=True, protocols=(PAPER.name,),
                                  summary="the crude floor: 4/Ts, fixed shape, one significant digit"))
#: The backends this package registers itself (plugins come after them).
BUILTIN: tuple[str, ...] = tuple(_BACKENDS)


def protocol_adapter(backend: str | None, model: str | None, adapter: str | None, protocol: str) -> str | None:
    """The ``--adapter`` a design passes to its backend in ``protocol``.

    As given when given; on the embedded llama.cpp backend in the paper protocol, the
    registry's paper specialist for that model, or ``"none"`` (the assisted agent was
    trained on prompts with the design table and is never used without it).
    """
    if adapter is not None or get_protocol(protocol).adapter_key == DEFAULT.adapter_key:
        return adapter  # the backend loads the default protocol's adapter itself
    from controlagent.catalog.models import chosen_adapter, load_registry

    cfg = load_config().with_overrides(backend=backend, model=model)
    if cfg.backend != "llamacpp":
        return adapter
    registry = load_registry()
    name = cfg.model or registry.default
    if name not in registry.entries:
        return "none"  # a model given by path has no registered specialist
    found = chosen_adapter(None, name, registry, protocol)
    return str(found) if found is not None else "none"
