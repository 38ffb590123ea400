"""The central agent: route a plant to one of the six task-specific agents.

The LLM is asked to route; its answer is cross-checked against the class computed from
the poles, order and delay. On disagreement the computed class wins unless the caller
trusts the LLM, and both are recorded.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from controlagent.agents import templates
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements

ROUTE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "summary": {"type": "string", "maxLength": 300},
        "analysis": {"type": "string", "maxLength": 300},
        "agent": {"type": "integer", "minimum": 1, "maximum": 6},
    },
    "required": ["summary", "analysis", "agent"],
}


@dataclass(frozen=True)
class Route:
    """Which agent designs, and how that was decided."""

    agent: int
    computed_agent: int
    llm_agent: int | None
    summary: str
    analysis: str
    agreed: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def route_messages(plant: Plant, req: Requirements) -> list[dict[str, str]]:
    return [{"role": "system", "content": templates.load("router.txt")},
            {"role": "user", "content": templates.render("router_user.txt", plant=str(plant),
                                                         requirements=req.describe())}]


def route(plant: Plant, req: Requirements, chat_backend: Any | None = None, trust_llm: bool = False,
          seed: int | None = None) -> Route:
    """Route with the LLM when a chat backend is given, always cross-checked by computation."""
    computed = plant.agent
    if chat_backend is None:
        poles = ", ".join(f"{p.real:.4g}{p.imag:+.4g}j" if p.imag else f"{p.real:.4g}" for p in plant.poles)
        analysis = f"order {plant.order}, poles {poles}" + (f", delay {plant.delay:g} s" if plant.delay else "")
        return Route(computed, computed, None, req.describe(), analysis, True)
    r = chat_backend.chat(route_messages(plant, req), schema=ROUTE_SCHEMA, seed=seed, max_tokens=200)
    parsed = r.parsed if isinstance(r.parsed, dict) else {}
    llm_agent = parsed.get("agent") if isinstance(parsed.get("agent"), int) else None
    chosen = llm_agent if (trust_llm and llm_agent in range(1, 7)) else computed
    return Route(chosen, computed, llm_agent, str(parsed.get("summary", "")), str(parsed.get("analysis", "")),
                 llm_agent == computed)
