"""The six task-specific agents as data: instruction, knobs with bounds, budget, structure.

One design loop (:mod:`controlagent.agents.loop`) runs every agent; agents differ only
in these specs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from controlagent.control.plant import AGENT_CLASSES


@dataclass(frozen=True)
class Knob:
    """One design parameter the LLM chooses, with the bounds the loop enforces."""

    name: str
    low: float
    high: float
    low_inclusive: bool = True

    def check(self, value: float) -> str | None:
        """None when ``value`` is allowed, else the reason in a sentence."""
        if self.low_inclusive and value < self.low or not self.low_inclusive and value <= self.low:
            return f"{self.name} = {value:g} is below its bound {'>=' if self.low_inclusive else '>'} {self.low:g}"
        if value > self.high:
            return f"{self.name} = {value:g} is above its bound <= {self.high:g}"
        return None


OMEGA_L = Knob("omega_L", 0.0, 1e4, low_inclusive=False)
BETA_B = Knob("beta_b", 0.0, 100.0)
BETA_L = Knob("beta_l", 1.0, 100.0)


@dataclass(frozen=True)
class AgentSpec:
    """Everything that makes one task-specific agent what it is."""

    number: int
    knobs: tuple[Knob, ...]
    budget: int

    @property
    def name(self) -> str:
        return AGENT_CLASSES[self.number]

    @property
    def lead(self) -> bool:
        """Whether its controller carries a lead (the knob ``beta_l``)."""
        return any(k.name == BETA_L.name for k in self.knobs)

    @property
    def knob_names(self) -> tuple[str, ...]:
        return tuple(k.name for k in self.knobs)

    @property
    def instruction(self) -> str:
        """Template name of the full design instruction (``compact/`` holds the short one)."""
        return f"agent{self.number}.txt"

    def schema(self, design_chars: int = 400) -> dict[str, Any]:
        """JSON schema of an answer: reasoning text plus exactly one number per knob."""
        n = len(self.knobs)
        return {
            "type": "object",
            "properties": {
                "design": {"type": "string", "maxLength": design_chars},
                "parameter": {"type": "array", "items": {"type": "number", "minimum": -1e6, "maximum": 1e6},
                              "minItems": n, "maxItems": n},
            },
            "required": ["design", "parameter"],
        }


PI = (OMEGA_L, BETA_B)
PI_LEAD = (OMEGA_L, BETA_B, BETA_L)

#: The paper's budgets: 10 (agents 1, 3), 20 (2, 4, 5), 30 (6).
AGENTS: dict[int, AgentSpec] = {
    1: AgentSpec(1, PI, 10),
    2: AgentSpec(2, PI, 20),
    3: AgentSpec(3, PI_LEAD, 10),
    4: AgentSpec(4, PI_LEAD, 20),
    5: AgentSpec(5, PI, 20),
    6: AgentSpec(6, PI_LEAD, 30),
}

#: The agents whose controller carries a lead (``beta_l``): 3, 4 and 6.
LEAD_AGENTS: frozenset[int] = frozenset(n for n, spec in AGENTS.items() if spec.lead)


def check_agent(agent: Any) -> int:
    """``agent`` when it is one of :data:`AGENTS`, else a :class:`ValueError`.

    >>> check_agent(3), sorted(LEAD_AGENTS)
    (3, [3, 4, 6])
    """
    if agent not in tuple(AGENTS):  # a tuple: an unhashable agent is refused alike
        raise ValueError(f"agent must be 1-6, got {agent!r}")
    return agent
