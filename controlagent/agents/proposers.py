"""Who answers a design prompt: a chat backend (any LLM) or the expert engineer."""

from __future__ import annotations

import hashlib
import json
import math
import random
import time
from typing import Any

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


class ExpertProposer:
    """The rule-based expert engineer behind the same interface (no LLM).

    It reads the plant, the requirements and the measured history directly, and answers
    the same JSON an LLM would, so its traces can teach a small model. With the design
    table on it names the row it takes (its pick is always a row). ``perturb`` is the
    share of tasks whose first answer is a deliberately wrong bandwidth (marked
    ``teach=False``), so teacher traces also show how to recover from feedback.
    """

    backend, model, adapter = "expert", "expert-rules", None

    def __init__(self, perturb: float = 0.0, seed: int = 0):
        if not 0.0 <= perturb <= 1.0:
            raise ValueError(f"perturb must be in [0, 1], got {perturb}")
        self.perturb = perturb
        self.seed = seed

    def _rng(self, context: DesignContext) -> random.Random:
        key = json.dumps([self.seed, context.plant.to_dict(), context.requirements.to_dict()], sort_keys=True)
        return random.Random(int(hashlib.sha256(key.encode()).hexdigest()[:16], 16))

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        from controlagent.agents.expert import propose
        from controlagent.agents.table import design_table, label

        start = time.perf_counter()
        spec = context.spec
        teach = True
        if options.table and options.python_agent:
            rows, pick = context.table or design_table(spec.number, context.plant, context.requirements,
                                                       context.attempts)
            design, parameter = f"Row {label(pick)}: {rows[pick].rule}.", rows[pick].parameter
        else:
            p = propose(spec.number, context.plant, context.requirements, context.attempts)
            design, parameter = p.design, p.parameter
        if self.perturb and not context.attempts:
            rng = self._rng(context)
            if rng.random() < self.perturb:
                factor = math.exp(rng.choice((-1, 1)) * rng.uniform(0.7, 2.5))
                parameter = [min(parameter[0] * factor, 1e4), *parameter[1:]]
                design, teach = "A deliberately off-target bandwidth, to learn from the feedback.", False
        parsed = {"design": design, "parameter": [float(f"{v:.6g}") for v in parameter]}
        return Answer(json.dumps(parsed), parsed, None, 0, 0, time.perf_counter() - start, teach=teach)
