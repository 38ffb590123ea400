"""Training prompts rendered and tokenized exactly as the llama.cpp backend does at inference.

The chat template, BOS/EOS texts and tokenizer all come from the same GGUF through
llama.cpp (vocabulary only, no weights), with the same code
(:func:`controlagent.llm.chat_templates.model_template` and
:func:`~controlagent.llm.chat_templates.prompt_tokens`) as
:class:`controlagent.llm.llamacpp.LlamaCppBackend`, so the prompt a fine-tuned model
learns on is byte-identical to the one it is later asked with.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from controlagent.llm.chat_templates import model_template, prompt_tokens, token_text
from controlagent.catalog.models import ResolvedModel, resolve_model


class PromptRenderer:
    """Render and tokenize chats for one registered base model."""

    def __init__(self, model: str | ResolvedModel) -> None:
        from controlagent.llm.runtime import import_llama_cpp

        self.model = resolve_model(model) if isinstance(model, str) else model
        llama_cpp = import_llama_cpp()
        self.llama = llama_cpp.Llama(model_path=str(self.model.path), vocab_only=True, verbose=False)
        source = self.model.chat_template or self.llama.metadata.get("tokenizer.chat_template")
        if not source:
            raise ValueError(f"{self.model.name!r} has no chat template")
        self.bos_id = self.llama.token_bos()
        self.eos_id = self.llama.token_eos()
        self.eos_text = token_text(self.llama, self.eos_id)
        self.template = model_template(self.llama, source)

    def render(self, messages: Sequence[Mapping[str, Any]]) -> str:
        """The prompt for `messages` (system/user turns), ending with the assistant prefix."""
        return self.template.render([{"role": m["role"], "content": m["content"]} for m in messages])

    def prompt_tokens(self, prompt: str) -> list[int]:
        """The prompt's tokens exactly as the llama.cpp backend reads them (:func:`~controlagent.llm.chat_templates.prompt_tokens`)."""
        return prompt_tokens(self.llama, prompt)

    def answer_tokens(self, answer: str) -> list[int]:
        """The tokens the model should generate: the answer, then end-of-turn (EOS)."""
        tokens = self.llama.tokenize(answer.encode("utf-8"), add_bos=False, special=False)
        return [*tokens, self.eos_id]

    def encode(self, chat: Sequence[Mapping[str, Any]], max_len: int) -> dict[str, list[int]] | None:
        """``input_ids``/``labels`` for a chat ending in the assistant answer; labels -100 on the prompt.

        None when the prompt alone does not fit `max_len` (the answer is cut to fit).
        """
        *prompt_msgs, last = chat
        if last["role"] != "assistant":
            raise ValueError("the last message of a training chat must be the assistant's answer")
        p = self.prompt_tokens(self.render(prompt_msgs))
        a = self.answer_tokens(last["content"])
        if len(p) >= max_len:
            return None
        a = a[: max_len - len(p)]
        return {"input_ids": p + a, "labels": [-100] * len(p) + a}

    def close(self) -> None:
        self.llama.close()
