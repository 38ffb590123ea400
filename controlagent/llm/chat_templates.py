"""Render chat messages into a prompt with a model's Jinja chat template, losing nothing.

Chat templates differ in what they do with a system message: some render it, some
raise (no system role), and some silently drop it (llama-cpp-python's built-in
``gemma`` format does). We render with the model's own template and then check that
every message's text made it into the prompt. When the template raises or drops a
message, the system text is folded into the first user turn and the prompt rendered
again; when content is still missing, rendering fails loudly.

It is also the one home of what must match between training and inference on a GGUF
model: the template bound to the model's BOS/EOS texts (:func:`model_template`) and
the tokens of a rendered prompt (:func:`prompt_tokens`). The llama.cpp backend and the
fine-tuning kit's :class:`~controlagent.finetune.prompt.PromptRenderer` both call them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from controlagent.llm.base import Message
from controlagent.llm.errors import LLMError
from controlagent.llm.runtime import import_llama_cpp


class ChatTemplate:
    """A Jinja chat template bound to a model's BOS/EOS token texts.

    Parameters
    ----------
    source
        The Jinja template text (Hugging Face chat-template conventions).
    bos_token, eos_token
        Token texts the template may reference as ``bos_token`` / ``eos_token``.
    """

    def __init__(self, source: str, *, bos_token: str = "", eos_token: str = "") -> None:
        self.source = source
        formatter = import_llama_cpp().llama_chat_format.Jinja2ChatFormatter
        try:
            self._formatter = formatter(
                source, eos_token=eos_token, bos_token=bos_token, add_generation_prompt=True
            )
        except Exception as exc:  # noqa: BLE001 - jinja2's syntax and security errors have no common base here
            line = getattr(exc, "lineno", None)
            where = f" (line {line})" if isinstance(line, int) else ""
            raise LLMError(f"the chat template is not valid Jinja{where}: {' '.join(str(exc).split())[:200]}") from None

    def render(self, messages: Sequence[Message]) -> str:
        """The prompt for `messages`, ending with the assistant's generation prefix.

        Raises
        ------
        LLMError
            When the template loses message content even with the system text folded
            into the first user turn.
        """
        failure = ""
        for attempt in (list(messages), fold_system(messages)):
            try:
                prompt = self._formatter(messages=attempt).prompt
            except Exception as exc:  # a template's raise_exception() or a Jinja error
                failure = f"the chat template failed: {exc}"
                continue
            lost = [m["role"] for m in attempt if m["content"].strip() not in prompt]
            if not lost:
                return prompt
            failure = f"the chat template drops the content of {', '.join(lost)} message(s)"
        raise LLMError(failure)


def fold_system(messages: Sequence[Message]) -> list[Message]:
    """Move all system text into the first user turn (for templates without a system role).

    With no user turn at all, the system text becomes one.
    """
    system = "\n\n".join(m["content"] for m in messages if m["role"] == "system")
    rest = [Message(role=m["role"], content=m["content"]) for m in messages if m["role"] != "system"]
    if not system:
        return rest
    for index, message in enumerate(rest):
        if message["role"] == "user":
            rest[index] = Message(role="user", content=f"{system}\n\n{message['content']}")
            return rest
    return [Message(role="user", content=system), *rest]


def token_text(llama: Any, token: int) -> str:
    """The text of one special token of a loaded ``Llama`` (``""`` for a token id below 0: none)."""
    if token < 0:
        return ""
    return llama.detokenize([token], special=True).decode("utf-8", errors="replace")


def model_template(llama: Any, source: str) -> ChatTemplate:
    """The chat template `source` bound to the BOS and EOS texts of a loaded ``Llama``."""
    bos, eos = (token_text(llama, t) for t in (llama.token_bos(), llama.token_eos()))
    return ChatTemplate(source, bos_token=bos, eos_token=eos)


def prompt_tokens(llama: Any, prompt: str) -> list[int]:
    """The tokens of a rendered prompt: special tokens parsed, one BOS when the model wants one.

    A template that writes the BOS text itself and a tokenizer that adds one would give
    two; the second is dropped. Training and inference tokenize prompts only here.
    """
    tokens = llama.tokenize(prompt.encode("utf-8"), add_bos=True, special=True)
    if len(tokens) > 1 and tokens[0] == tokens[1] == llama.token_bos():
        tokens = tokens[1:]
    return tokens
