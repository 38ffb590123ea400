"""Who answers a design prompt: a chat backend (any LLM) or a rule-based engineer.

Every kind of proposer is a :class:`ProposerKind`, read from the one registry of
backends (:func:`controlagent.llm.factory.register_backend`, where the rule-based
engineers are registered beside the chat backends and plugins), and built by one
factory, :func:`make_proposer`; the CLI, the library API and the benchmark all go
through it (by :func:`protocol_proposer`, which adds the protocol's checks and adapter),
so no caller knows a proposer by name. A kind lists the options it uses and
refuses the others, so a flag is never silently ignored. :data:`PROPOSERS` holds the
kinds of the built-in backends; a plugin's kind is read from the registry when named.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from controlagent.agents.loop import Answer, DesignContext, LoopOptions, loop_budget
from controlagent.agents.specs import OMEGA_L
from controlagent.catalog.config import ConfigError, load_config
from controlagent.llm.factory import (BUILTIN, BackendInfo, available_backends, backend_info, backend_target, make_backend,
                                      registered)
from controlagent.protocols import NAMES, check_protocol


class ChatProposer:
    """Adapts a :class:`controlagent.llm.base.ChatBackend` to the design loop."""

    samples = True  # another seed can give another answer, so a repeated design is resampled

    def __init__(self, chat_backend: Any, adapter: str | None = None):
        self.chat_backend: Any = chat_backend
        self.backend = chat_backend.name
        self.model = chat_backend.model_id
        loaded = getattr(chat_backend, "adapter", None)  # the llamacpp backend may load a default adapter
        self.adapter = adapter if adapter and str(adapter).lower() != "none" else getattr(loaded, "name", None)

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        r = self.chat_backend.chat(messages, schema=schema, temperature=options.temperature, seed=options.seed,
                                   max_tokens=options.max_tokens)
        return Answer(r.text, r.parsed, r.error, r.prompt_tokens, r.completion_tokens, r.wall_s)

    def close(self) -> None:
        """Release the model (or the HTTP session)."""
        self.chat_backend.close()


def rules() -> list[str]:
    """The names of the registered rule backends, in the order of registration.

    >>> rules()
    ['expert', 'stepwise', 'hand-rule']
    """
    return [name for name, info in registered().items() if info.rule]


class RuleProposer:
    """A rule-based engineer behind the same interface as a language model (no LLM).

    It reads the plant, the requirements and the measured history directly, and answers
    the same JSON an LLM would, so its traces can teach a small model. The expert, with
    the design table on, names the row it takes (its pick is always a row). ``perturb``
    is the share of tasks whose first answer is a deliberately wrong bandwidth (marked
    ``teach=False``), so teacher traces also show how to recover from feedback.
    """

    samples = False  # a pure function of the prompt's facts: asking again repeats the answer

    def __init__(self, rule: str = "expert", perturb: float = 0.0, seed: int = 0):
        if rule not in rules():
            raise ValueError(f"unknown rule {rule!r}; choose one of {', '.join(rules())}")
        if not 0.0 <= perturb <= 1.0:
            raise ValueError(f"perturb must be in [0, 1], got {perturb}")
        self.rule = rule
        self.backend, self.model, self.adapter = rule, "expert-rules" if rule == "expert" else rule, None
        self.perturb = perturb
        self.seed = seed

    chat_backend = None  # routing is computed, not asked

    def close(self) -> None:
        """Nothing to release."""

    def _rng(self, context: DesignContext) -> random.Random:
        key = json.dumps([self.seed, context.plant.to_dict(), context.requirements.to_dict()], sort_keys=True)
        return random.Random(int(hashlib.sha256(key.encode()).hexdigest()[:16], 16))

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        from controlagent.agents.table import design_table, label

        start = time.perf_counter()
        spec = context.spec
        teach = True
        budget = loop_budget(spec, options)
        if options.table and self.rule == "expert":
            rows, pick = context.table or design_table(spec.number, context.plant, context.requirements,
                                                       context.attempts, budget)
            design, parameter = f"Row {label(pick)}: {rows[pick].rule}.", rows[pick].parameter
        else:
            # every rule is told the loop's budget (the expert's last resort knows the last iteration)
            p = backend_target(self.rule)(spec.number, context.plant, context.requirements, context.attempts, budget)
            design, parameter = p.design, p.parameter
        if self.perturb and not context.attempts:
            rng = self._rng(context)
            if rng.random() < self.perturb:
                factor = math.exp(rng.choice((-1, 1)) * rng.uniform(0.7, 2.5))
                parameter = [min(parameter[0] * factor, OMEGA_L.high), *parameter[1:]]
                design, teach = "A deliberately off-target bandwidth, to learn from the feedback.", False
        parsed = {"design": design, "parameter": [float(f"{v:.6g}") for v in parameter]}
        return Answer(json.dumps(parsed), parsed, None, 0, 0, time.perf_counter() - start, teach=teach)


# --------------------------------------------------------------------------- the registry

@dataclass(frozen=True)
class ProposerKind:
    """One registered kind of proposer: a registered backend's :class:`~controlagent.llm.factory.BackendInfo`, built.

    Attributes
    ----------
    name : str
        What ``--backend`` (or ``backend=``) says.
    model : str or None
        Its fixed model id when it has one (a rule set), else None (the backend resolves it).
    build : callable
        ``build(name, seed, **options) -> proposer``.
    options, local, protocols, threads, remote, rule
        As the backend registered them (``BackendInfo``): any option not in ``options`` is
        refused, :func:`check_kind_protocol` refuses a protocol not in ``protocols``; a
        ``local`` kind has progress say it loads a model and compact prompts by default; a
        ``remote`` one has its ``base_url`` checked, and stored masked, before a run.
    """

    name: str
    options: frozenset[str]
    local: bool
    model: str | None
    build: Callable[..., Any]
    protocols: tuple[str, ...] = NAMES
    threads: bool = False
    remote: bool = False
    rule: bool = False

    @property
    def llm(self) -> bool:
        """It answers with a language model (a rule set does not)."""
        return not self.rule


def _build_rule(name: str, seed: int, perturb: float | None = None) -> RuleProposer:
    return RuleProposer(name, perturb or 0.0, seed)


def _build_chat(name: str, seed: int, **options: Any) -> ChatProposer:
    return ChatProposer(make_backend(name, **options), options.get("adapter"))


def _kind(name: str, info: BackendInfo) -> ProposerKind:
    """The proposer kind of a registered backend."""
    if info.rule:
        return ProposerKind(name, info.options, info.local, RuleProposer(name).model, _build_rule, info.protocols,
                            info.threads, info.remote, rule=True)
    return ProposerKind(name, info.options, info.local, None, _build_chat, info.protocols, info.threads, info.remote)


#: The kinds of the built-in backends (the chat backends, then the rules), by name.
PROPOSERS: dict[str, ProposerKind] = {name: _kind(name, backend_info(name)) for name in BUILTIN}


def check_kind_protocol(kind: ProposerKind, protocol: str) -> None:
    """Refuse a proposer kind in a protocol it does not run in.

    >>> check_kind_protocol(PROPOSERS["hand-rule"], "assisted")
    Traceback (most recent call last):
    ...
    controlagent.catalog.config.ConfigError: backend 'hand-rule' runs only in the paper protocol, not in 'assisted'
    """
    if protocol not in kind.protocols:
        runs = " and ".join(f"the {p} protocol" for p in kind.protocols)
        raise ConfigError(f"backend {kind.name!r} runs only in {runs}, not in {protocol!r}")


def proposer_kind(backend: str | None = None) -> ProposerKind:
    """The kind ``backend`` names; None means the config file's ``backend`` (default llamacpp).

    >>> proposer_kind("expert").model
    'expert-rules'
    """
    name = (backend or load_config().backend).lower()
    if name in PROPOSERS:
        return PROPOSERS[name]
    if name not in available_backends():
        known = sorted(set(PROPOSERS) | set(available_backends()))
        raise ConfigError(f"unknown backend {name!r}; available: {', '.join(known)}")
    return _kind(name, backend_info(name))


def make_proposer(backend: str | None = None, *, seed: int = 0, on_load: Callable[[str], None] | None = None,
                  **options: Any) -> Any:
    """Build the proposer ``backend`` names, refusing options it cannot use.

    Parameters
    ----------
    backend : str, optional
        A :data:`PROPOSERS` name or a registered chat backend; None reads the config file.
    seed : int
        Seed of a rule-based proposer's own choices (LLM sampling seeds go per call).
    on_load : callable, optional
        Told ``"loading model ..."`` before a local model loads.
    **options
        ``model``, ``adapter``, ``base_url``, ``api_key_env``, ``n_threads``, ``perturb``;
        None (or a zero ``perturb``) means not given.

    Examples
    --------
    >>> make_proposer("expert").model
    'expert-rules'
    >>> make_proposer("expert", model="smollm2-135m-instruct")
    Traceback (most recent call last):
    ...
    controlagent.catalog.config.ConfigError: backend 'expert' cannot use --model; drop it
    """
    kind = proposer_kind(backend)
    given = {k: v for k, v in options.items() if v is not None and not (k == "perturb" and v == 0)}
    refused = [k for k in given if k not in kind.options]
    if refused:
        flags = ", ".join(f"--{k.replace('_', '-')}" for k in refused)
        raise ConfigError(f"backend {kind.name!r} cannot use {flags}; drop {'it' if len(refused) == 1 else 'them'}")
    if kind.local and on_load is not None:
        on_load("loading model ...")
    return kind.build(kind.name, seed, **given)


def protocol_proposer(backend: str | None, protocol: str, *, seed: int = 0,
                      on_load: Callable[[str], None] | None = None, **options: Any) -> Any:
    """The proposer ``backend`` names, set up for ``protocol``: the one way from a design's settings to a proposer.

    The protocol must be one the backend runs in; on a backend that loads adapters, an
    adapter not given is the protocol's (:func:`controlagent.llm.factory.protocol_adapter`).
    The rest is :func:`make_proposer`'s. The library API and the benchmark both build here.

    >>> protocol_proposer("stepwise", "paper").model
    'stepwise'
    """
    kind = proposer_kind(backend)
    check_kind_protocol(kind, check_protocol(protocol))
    if "adapter" in kind.options:
        from controlagent.llm.factory import protocol_adapter

        options["adapter"] = protocol_adapter(kind.name, options.get("model"), options.get("adapter"), protocol)
    return make_proposer(kind.name, seed=seed, on_load=on_load, **options)
