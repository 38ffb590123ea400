"""Who answers a design prompt: a chat backend (any LLM) or the expert engineer."""

from __future__ import annotations

import hashlib
import json
import math
import random
import time
from typing import Any, Callable

from controlagent.agents.loop import Answer, DesignContext, LoopOptions


class ChatProposer:
    """Adapts a :class:`controlagent.llm.base.ChatBackend` to the design loop."""

    def __init__(self, chat_backend: Any, adapter: str | None = None):
        self.chat_backend = chat_backend
        self.backend = chat_backend.name
        self.model = chat_backend.model_id
        loaded = getattr(chat_backend, "adapter", None)  # the llamacpp backend may load a default adapter
        self.adapter = adapter if adapter and str(adapter).lower() != "none" else getattr(loaded, "name", None)

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        r = self.chat_backend.chat(messages, schema=schema, temperature=options.temperature, seed=options.seed,
                                   max_tokens=options.max_tokens)
        return Answer(r.text, r.parsed, r.error, r.prompt_tokens, r.completion_tokens, r.wall_s)


def _rule(name: str) -> Callable[..., Any]:
    """The rule function behind a rule proposer (imported late: the expert is heavy)."""
    if name == "expert":
        from controlagent.agents.expert import propose
        return propose
    from controlagent.agents import rules
    return {"stepwise": rules.stepwise, "hand-rule": rules.hand_rule}[name]


#: Rule proposers by name: what they are, for ``--method`` help and errors.
RULES: dict[str, str] = {
    "expert": "the expert engineer: Bode phase sizing and a settling-time search",
    "stepwise": "the paper-protocol teacher: doubling, halving and bracketing with its arithmetic shown",
    "hand-rule": "the crude floor: 4/Ts, fixed shape, ratio rescaling, one significant digit",
}


class RuleProposer:
    """A rule-based engineer behind the same interface as a language model (no LLM).

    It reads the plant, the requirements and the measured history directly, and answers
    the same JSON an LLM would, so its traces can teach a small model. The expert, with
    the design table on, names the row it takes (its pick is always a row). ``perturb``
    is the share of tasks whose first answer is a deliberately wrong bandwidth (marked
    ``teach=False``), so teacher traces also show how to recover from feedback.
    """

    def __init__(self, rule: str = "expert", perturb: float = 0.0, seed: int = 0):
        if rule not in RULES:
            raise ValueError(f"unknown rule {rule!r}; choose one of {', '.join(RULES)}")
        if not 0.0 <= perturb <= 1.0:
            raise ValueError(f"perturb must be in [0, 1], got {perturb}")
        self.rule = rule
        self.backend, self.model, self.adapter = ("expert", "expert-rules", None) if rule == "expert" else \
            ("rule", rule, None)
        self.perturb = perturb
        self.seed = seed

    def _rng(self, context: DesignContext) -> random.Random:
        key = json.dumps([self.seed, context.plant.to_dict(), context.requirements.to_dict()], sort_keys=True)
        return random.Random(int(hashlib.sha256(key.encode()).hexdigest()[:16], 16))

    def perturbs(self, context: DesignContext) -> bool:
        """Whether this task's first answer is the deliberately wrong one."""
        return bool(self.perturb) and self._rng(context).random() < self.perturb

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        from controlagent.agents.table import design_table, label

        start = time.perf_counter()
        spec = context.spec
        teach = True
        if options.table and self.rule == "expert":
            rows, pick = context.table or design_table(spec.number, context.plant, context.requirements,
                                                       context.attempts)
            design, parameter = f"Row {label(pick)}: {rows[pick].rule}.", rows[pick].parameter
        else:
            p = _rule(self.rule)(spec.number, context.plant, context.requirements, context.attempts)
            design, parameter = p.design, p.parameter
        if not context.attempts and self.perturbs(context):
            rng = self._rng(context)
            rng.random()
            factor = math.exp(rng.choice((-1, 1)) * rng.uniform(0.7, 2.5))
            parameter = [min(parameter[0] * factor, 1e4), *parameter[1:]]
            design, teach = "A deliberately off-target bandwidth, to learn from the feedback.", False
        parsed = {"design": design, "parameter": [float(f"{v:.6g}") for v in parameter]}
        return Answer(json.dumps(parsed), parsed, None, 0, 0, time.perf_counter() - start, teach=teach)


def ExpertProposer(perturb: float = 0.0, seed: int = 0) -> RuleProposer:  # noqa: N802 - the old name
    """The expert engineer as a proposer (a :class:`RuleProposer` with ``rule="expert"``)."""
    return RuleProposer("expert", perturb, seed)
