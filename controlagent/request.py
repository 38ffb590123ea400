"""One design request, checked once: what to design for (:class:`DesignRequest`) and who designs (:class:`BackendChoice`).

Every caller builds these two values with :func:`design_request` and :func:`backend_choice`
before any model loads: :func:`controlagent.design`, :meth:`controlagent.Agent.design`
and ``controlagent design``. After that only the typed values travel; nothing downstream
checks the numbers again.

>>> import numpy as np
>>> r = design_request("5/(s+2)", pm=60, ts=(0.5, 3), seed=np.int64(2))
>>> r.plant.order, r.requirements.phase_margin_min, r.options.seed
(1, 60.0, 2)
>>> design_request("5/(s+2)", pm=60, ts=(0.5, 3), max_iter=0)
Traceback (most recent call last):
...
controlagent.arguments.ArgumentError: max_iter must be within [1, 1000], got 0
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from controlagent.arguments import ArgumentError, name, optional_real, whole
from controlagent.control.plant import Plant, as_plant
from controlagent.control.requirements import Requirements, requirements

@dataclass(frozen=True)
class DesignOptions:
    """How one design runs: the budget, sampling, prompt length and routing (None: the agent's default)."""

    max_iter: int | None = None
    seed: int = 0
    temperature: float | None = None
    compact: bool | None = None
    route: str | None = None
    trust_router: bool | None = None


@dataclass(frozen=True)
class DesignRequest:
    """What to design for: the plant, the requirements and the :class:`DesignOptions`."""

    plant: Plant
    requirements: Requirements
    options: DesignOptions = DesignOptions()


@dataclass(frozen=True)
class BackendChoice:
    """Who designs: the backend and its options (None: the config file's or the built-in default)."""

    backend: str | None = None
    protocol: str | None = None
    model: str | None = None
    adapter: str | None = None
    base_url: str | None = None
    api_key_env: str | None = None
    n_threads: int | None = None

    def loader_options(self) -> dict[str, Any]:
        """The keyword options a backend loads with (what makes two loaded agents the same)."""
        return {"model": self.model, "adapter": self.adapter, "base_url": self.base_url,
                "api_key_env": self.api_key_env, "n_threads": self.n_threads}


def _flag(argument: str, value: Any, message: str) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise ArgumentError(f"{argument} must be {message}")
    return value


def design_options(*, max_iter: Any = None, seed: Any = 0, temperature: Any = None, compact: Any = None,
                   route: Any = None, trust_router: Any = None) -> DesignOptions:
    """:class:`DesignOptions` with every value checked (numbers made plain, ranges bounded as the CLI's flags)."""
    from controlagent.catalog.limits import MAX_ITERATIONS
    from controlagent.llm.base import check_sampling

    options = DesignOptions(
        max_iter=None if max_iter is None else whole("max_iter", max_iter, 1, MAX_ITERATIONS),
        seed=whole("seed", seed, 0, 2**32 - 2), temperature=optional_real("temperature", temperature),
        compact=_flag("compact", compact, "True, False or None"), route=route,
        trust_router=_flag("trust_router", trust_router, "True or False"))
    check_sampling(temperature=options.temperature, seed=options.seed)
    return options


def design_request(plant: Any, *, pm: Any, ts: Any, sse: Any = None, gm: Any = None, overshoot: Any = None,
                   delay: Any = None, **options: Any) -> DesignRequest:
    """The :class:`DesignRequest` for ``plant`` (see :func:`controlagent.design` for the arguments)."""
    return DesignRequest(as_plant(plant, delay=optional_real("delay", delay)),
                         requirements(pm, ts, sse, gm, overshoot), design_options(**options))


def backend_choice(backend: Any = None, *, protocol: Any = None, model: Any = None, adapter: Any = None,
                   base_url: Any = None, api_key_env: Any = None, n_threads: Any = None) -> BackendChoice:
    """The :class:`BackendChoice`, each name a non-empty string and the protocol a known one."""
    from controlagent.protocols import check_protocol

    if protocol is not None:
        if not isinstance(protocol, str):
            raise ArgumentError(f"protocol must be a string, got {type(protocol).__name__}")
        check_protocol(protocol)
    return BackendChoice(name("backend", backend), protocol, name("model", model), name("adapter", adapter),
                         name("base_url", base_url), name("api_key_env", api_key_env),
                         n_threads)
