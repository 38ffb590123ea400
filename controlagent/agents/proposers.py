"""Who answers a design prompt: a chat backend (any LLM) or the expert engineer."""

from __future__ import annotations

import json
import time
from typing import Any

from controlagent.agents.loop import Answer, DesignContext, LoopOptions


class ChatProposer:
    """Adapts a :class:`controlagent.llm.base.ChatBackend` to the design loop."""

    def __init__(self, chat_backend: Any, adapter: str | None = None):
        self.chat_backend = chat_backend
        self.backend = chat_backend.name
        self.model = chat_backend.model_id
        self.adapter = adapter

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        r = self.chat_backend.chat(messages, schema=schema, temperature=options.temperature, seed=options.seed,
                                   max_tokens=options.max_tokens)
        return Answer(r.text, r.parsed, r.error, r.prompt_tokens, r.completion_tokens, r.wall_s)


class ExpertProposer:
    """The rule-based expert engineer behind the same interface (no LLM).

    It reads the plant, the requirements and the measured history directly, and answers
    the same JSON an LLM would, so its traces can teach a small model.
    """

    backend, model, adapter = "expert", "expert-rules", None

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        from controlagent.agents.expert import propose

        start = time.perf_counter()
        p = propose(context.spec.number, context.plant, context.requirements, context.attempts)
        parsed = {"design": p.design, "parameter": [float(f"{v:.6g}") for v in p.parameter]}
        return Answer(json.dumps(parsed), parsed, None, 0, 0, time.perf_counter() - start)
