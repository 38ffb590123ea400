"""A loaded design agent (:class:`Agent`) and the small cache behind :func:`controlagent.design`.

Loading the embedded model (and checking its files) takes seconds; designing with it,
about a second per iteration. An :class:`Agent` loads its backend once and designs
any number of plants with it; :func:`controlagent.design` keeps the agents it made in a
small cache, keyed by backend, protocol, model, adapter, the config file's settings and
the identity (path, size, modification time) of the model and adapter files, so
consecutive calls in one process load the model once. :func:`close` empties the cache.

Routing (which of the six task-specific agents designs) is computed from the plant's
poles, order and delay by default for the embedded model and the rule backends; with
``route="llm"`` the model is asked too (both answers go in the trace), and with
``trust_router=True`` its answer is followed.
"""

from __future__ import annotations

import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from controlagent.agents.loop import LoopOptions
from controlagent.agents.proposers import ProposerKind, check_kind_protocol, proposer_kind, protocol_proposer
from controlagent.agents.router import Route
from controlagent.outcome import Design, design_outcome
from controlagent.catalog.config import ConfigError, load_config
from controlagent.errors import ControlAgentError
from controlagent.protocols import DEFAULT, check_protocol
from controlagent.request import DesignRequest, design_request

#: The routing choices: ``"computed"`` (from the plant) or ``"llm"`` (ask the model, cross-check).
ROUTES: tuple[str, ...] = ("computed", "llm")
#: Agents :func:`controlagent.design` keeps loaded at most (the least recently used one is closed).
CACHE_SIZE = 2


def route_mode(kind: ProposerKind, route: str | None, trust_router: bool = False) -> str:
    """The routing a design with ``kind`` uses: ``route`` when given, else the kind's default.

    The embedded model and the rule sets route by the computed class; an HTTP or plugin
    model is asked (and cross-checked). ``trust_router`` needs the model to be asked.

    >>> from controlagent.agents.proposers import PROPOSERS
    >>> route_mode(PROPOSERS["llamacpp"], None), route_mode(PROPOSERS["openai"], None)
    ('computed', 'llm')
    >>> route_mode(PROPOSERS["llamacpp"], None, trust_router=True)
    'llm'
    """
    if route is not None and route not in ROUTES:
        raise ConfigError(f"unknown route {route!r}: route must be one of {', '.join(map(repr, ROUTES))}")
    if trust_router:
        if route == "computed":
            raise ConfigError("trust_router follows the LLM's routing, so it needs route='llm', not 'computed'")
        route = "llm"
    if route is None:
        route = "llm" if kind.llm and not kind.local else "computed"
    if route == "llm" and not kind.llm:
        raise ConfigError(f"backend {kind.name!r} has no language model to ask; route='llm' needs an LLM backend")
    return route


def default_protocol(kind: ProposerKind) -> str:
    """The protocol a design with ``kind`` runs in when none is named: assisted, unless it runs only in paper.

    >>> from controlagent.agents.proposers import PROPOSERS
    >>> default_protocol(PROPOSERS["llamacpp"]), default_protocol(PROPOSERS["hand-rule"])
    ('assisted', 'paper')
    """
    return DEFAULT.name if DEFAULT.name in kind.protocols else kind.protocols[0]


def _file_identity(*paths: str | Path | None) -> tuple[Any, ...]:
    """(path, size, mtime) of each file: a changed model or adapter file is a different key."""
    out = []
    for p in paths:
        if p is None:
            out.append(None)
            continue
        try:
            st = os.stat(p)
            out.append((str(p), st.st_size, st.st_mtime_ns))
        except OSError:
            out.append((str(p), None, None))
    return tuple(out)


class Agent:
    """A design agent with its backend (and model) loaded once, for many designs.

    Parameters
    ----------
    backend : str, optional
        ``"llamacpp"`` (the embedded model), ``"openai"``, ``"expert"``, ``"stepwise"``,
        ``"hand-rule"`` or a registered plugin; default: the config file's, else
        ``"llamacpp"``. ``stepwise`` and ``hand-rule`` run only in the paper protocol.
    protocol : {"assisted", "paper"}, optional
        The experiment (``docs/protocols.md``); on the embedded model it also picks the
        shipped adapter (the paper specialist or the assisted agent). Default: assisted,
        or paper for a backend that runs only there (:func:`default_protocol`).
    model, adapter, base_url, api_key_env : str, optional
        Backend options; one the backend cannot use is refused.
    n_threads : int, optional
        CPU threads of the embedded model (default: the config file's, else the physical
        cores). On a machine where other processes keep every core busy, 1 can be several
        times faster than all of them.
    route : {"computed", "llm"}, optional
        Default routing of :meth:`design` (see :func:`route_mode`).
    trust_router : bool
        Follow the LLM's routing even when it disagrees with the computed class
        (implies ``route="llm"``).
    progress : callable, optional
        Told ``"loading model ..."`` before a local model loads.

    Attributes
    ----------
    load_seconds : float
        Wall seconds the backend took to build (model load and file checks included).

    Examples
    --------
    >>> import controlagent as ca
    >>> with ca.Agent(backend="expert", protocol="paper") as agent:
    ...     d = agent.design("5/(s+2)", pm=60, ts=(0.5, 3))
    >>> d.success, d.protocol, d.route.computed_agent
    (True, 'paper', 1)
    """

    def __init__(self, backend: str | None = None, *, protocol: str | None = None, model: str | None = None,
                 adapter: str | None = None, base_url: str | None = None, api_key_env: str | None = None,
                 n_threads: int | None = None, route: str | None = None, trust_router: bool = False,
                 progress: Callable[[str], Any] | None = None) -> None:
        self.kind = proposer_kind(backend)
        protocol = default_protocol(self.kind) if protocol is None else protocol
        check_protocol(protocol)
        check_kind_protocol(self.kind, protocol)
        self.protocol = protocol
        self.route = route_mode(self.kind, route, trust_router)
        self.trust_router = trust_router
        start = time.perf_counter()
        self._proposer: Any = protocol_proposer(self.kind.name, protocol, on_load=progress, model=model,
                                                adapter=adapter, base_url=base_url, api_key_env=api_key_env,
                                                n_threads=n_threads)
        self.load_seconds = time.perf_counter() - start
        self._unreported_load = self.load_seconds  # the next design reports it
        self._closed = False
        self._lock = threading.RLock()
        self._files_at_load = self.files()

    @property
    def backend(self) -> str:
        """The backend's name."""
        return str(self._proposer.backend)

    @property
    def model(self) -> str:
        """The model id (with ``+adapter`` for a local model with one)."""
        return str(self._proposer.model)

    @property
    def adapter(self) -> str | None:
        """The adapter in use, or None."""
        return self._proposer.adapter

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    def files(self) -> tuple[Any, ...]:
        """Identity of the model and adapter files in use (empty without local files)."""
        key = getattr(getattr(self._proposer, "chat_backend", None), "_key", None)
        if key is None:
            return ()
        return _file_identity(getattr(key, "path", None), getattr(key, "adapter", None))

    def stale(self) -> bool:
        """True when closed, or when its model or adapter file changed on disk since it loaded."""
        return self._closed or self.files() != self._files_at_load

    def _ensure_loaded(self) -> float:
        """Seconds spent reloading a local model another backend replaced (0 when it is loaded)."""
        load = getattr(getattr(self._proposer, "chat_backend", None), "load", None)
        if load is None:
            return 0.0
        start = time.perf_counter()
        reloaded = load()
        return time.perf_counter() - start if reloaded else 0.0

    def design(self, plant: Any, *, pm: float, ts: tuple[float, float] | str, sse: float | None = None,
               gm: float | None = None, overshoot: float | None = None, max_iter: int | None = None,
               out: str | Path | None = None, progress: Callable[[str], Any] | None = None,
               delay: float | None = None, seed: int = 0, temperature: float | None = None,
               compact: bool | None = None, route: str | None = None,
               trust_router: bool | None = None) -> Design:
        """Design a controller for ``plant`` with this agent's loaded backend.

        The arguments are those of :func:`controlagent.design`; ``route`` and
        ``trust_router`` default to the agent's. Returns a :class:`~controlagent.Design`
        whose ``load_seconds`` is the model load this call paid for (the agent's first
        design reports the initial load, later ones 0 unless the model had to be reloaded).
        """
        request = design_request(plant, pm=pm, ts=ts, sse=sse, gm=gm, overshoot=overshoot, delay=delay,
                                 max_iter=max_iter, seed=seed, temperature=temperature, compact=compact,
                                 route=route, trust_router=trust_router)
        return self.run(request, out=out, progress=progress)

    def run(self, request: DesignRequest, *, out: str | Path | None = None,
            progress: Callable[[str], Any] | None = None) -> Design:
        """Design for a checked :class:`~controlagent.request.DesignRequest` (what :meth:`design` ends in)."""
        from controlagent.agents.loop import run_design
        from controlagent.outputs.files import prepare_dir

        with self._lock:
            if self._closed:
                raise ControlAgentError("this Agent is closed; make a new one")
            g, req, o = request.plant, request.requirements, request.options
            max_iter, seed, temperature, compact, route, trust_router = (
                o.max_iter, o.seed, o.temperature, o.compact, o.route, o.trust_router)
            trust = self.trust_router if trust_router is None else trust_router
            mode = route_mode(self.kind, route if route is not None else (None if trust else self.route), trust)
            out_dir = prepare_dir(out, "--out directory") if out is not None else None
            say: Callable[[str], Any] = progress or (lambda line: None)
            load_s = self._unreported_load + self._ensure_loaded()
            self._unreported_load = 0.0
            proposer = self._proposer
            start = time.perf_counter()
            rt = _route(g, req, proposer, mode, trust, seed)
            route_s = time.perf_counter() - start
            if rt.llm_agent is not None and not rt.agreed:
                say(f"router: the LLM chose agent {rt.llm_agent}, the plant is class {rt.computed_agent}; "
                    f"using {rt.agent}")
            from controlagent.agents.specs import AGENTS
            from controlagent.agents.memory import describe_attempt
            from controlagent.control.plant import AGENT_CLASSES

            spec = AGENTS[rt.agent]
            say(f"agent {spec.number} ({AGENT_CLASSES[spec.number]}, routing {mode}), budget {max_iter or spec.budget}, "
                f"{self.protocol} protocol, backend {proposer.backend} ({proposer.model}"
                f"{', adapter ' + proposer.adapter if proposer.adapter else ''})")
            options = LoopOptions(max_iter=max_iter, compact=self.kind.local if compact is None else compact,
                                  seed=seed, temperature=temperature, protocol=self.protocol)

            def on_iteration(k: int, attempt: Any) -> None:
                say(describe_attempt(k, attempt, spec.knob_names))

            trace_path = out_dir / "trace.jsonl" if out_dir is not None else None
            if trace_path is None:
                result = run_design(g, req, proposer, spec, options, on_iteration=on_iteration)
            else:
                from controlagent.outputs.trace_file import TraceWriter

                trace_path.unlink(missing_ok=True)
                with TraceWriter(trace_path) as tw:
                    tw.write("route", task=None, plant=g.to_dict(), requirements=req.to_dict(),
                             backend=proposer.backend, model=proposer.model, protocol=self.protocol,
                             **rt.to_dict(), routing=mode, load_seconds=load_s, route_seconds=route_s)
                    result = run_design(g, req, proposer, spec, options, trace=tw, on_iteration=on_iteration)
        return design_outcome(g, req, rt, result, proposer, self.protocol, out_dir, trace_path, load_s, route_s, mode)

    def close(self) -> None:
        """Release the model (or the HTTP session); the agent designs no more."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._proposer.close()

    def __enter__(self) -> Agent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        adapter = f", adapter={self.adapter!r}" if self.adapter else ""
        state = ", closed" if self._closed else ""
        return f"Agent(backend={self.backend!r}, model={self.model!r}{adapter}, protocol={self.protocol!r}{state})"


def _route(g: Any, req: Any, proposer: Any, mode: str, trust: bool, seed: int) -> Route:
    from controlagent.agents.router import route as route_plant

    if mode == "llm":
        return route_plant(g, req, proposer.chat_backend, trust_llm=trust, seed=seed)
    return route_plant(g, req, None)


# --------------------------------------------------------------------------- the cache of ca.design

_cache: OrderedDict[tuple[Any, ...], Agent] = OrderedDict()
_cache_lock = threading.RLock()


def _key(kind: ProposerKind, protocol: str, options: dict[str, Any]) -> tuple[Any, ...]:
    """What makes two designs share a loaded agent (the file identities are checked on use)."""
    home = tuple(os.environ.get(v) for v in ("CONTROLAGENT_HOME", "CONTROLAGENT_CONFIG", "CONTROLAGENT_CACHE"))
    config = load_config() if kind.llm else None
    return (kind.name, protocol, tuple(sorted(options.items())), config, home)


def cached_agent(backend: str | None, protocol: str, progress: Callable[[str], Any] | None = None,
                 **options: Any) -> Agent:
    """The cached :class:`Agent` for these settings, loading one when there is none (or its files changed).

    Rule backends are cheap and not cached.
    """
    check_protocol(protocol)
    kind = proposer_kind(backend)
    if not kind.llm:
        return Agent(kind.name, protocol=protocol, progress=progress, **options)
    key = _key(kind, protocol, options)
    with _cache_lock:
        agent = _cache.get(key)
        if agent is not None and agent.stale():
            _cache.pop(key)
            agent.close()
            agent = None
        if agent is None:
            agent = Agent(kind.name, protocol=protocol, progress=progress, **options)
            _cache[key] = agent
            while len(_cache) > CACHE_SIZE:
                _, old = _cache.popitem(last=False)
                old.close()
        _cache.move_to_end(key)
        return agent


def cached_agents() -> list[Agent]:
    """The agents :func:`controlagent.design` holds loaded now (least recently used first)."""
    with _cache_lock:
        return list(_cache.values())


def close() -> None:
    """Close every agent :func:`controlagent.design` keeps loaded, freeing their models.

    >>> import controlagent as ca
    >>> ca.close()
    >>> ca.session.cached_agents()
    []
    """
    with _cache_lock:
        while _cache:
            _, agent = _cache.popitem(last=False)
            agent.close()
