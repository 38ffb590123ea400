"""In-process llama.cpp backend (llama-cpp-python), with one loaded model per process.

The model stays loaded between calls (and between backends asking for the same model,
adapter and context size), so llama.cpp keeps the KV cache of the previous prompt and
only evaluates the tokens after the longest shared prefix: the agents' long, fixed
system prompts are evaluated once.

llama_cpp is imported when a backend is first made, never at ``controlagent --help``.
"""

from __future__ import annotations

import atexit
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controlagent.llm.base import ChatBackend, ChatDefaults, ChatRequest, Completion, TraceSink
from controlagent.llm.errors import BackendError, SchemaError
from controlagent.llm.grammar import schema_to_gbnf
from controlagent.llm.runtime import free_cores, import_llama_cpp, model_loading
from controlagent.llm.schema import JsonSchema
from controlagent.llm.templates import model_template, prompt_tokens, token_text
from controlagent.config import check_adapter_scale
from controlagent.models import (
    ModelError,
    Registry,
    ResolvedModel,
    check_adapter_file,
    check_model_file,
    chosen_adapter,
    load_registry,
    resolve_model,
)


@dataclass(frozen=True)
class _LoadKey:
    """What identifies a loaded model: file, adapter, adapter scale, context, threads."""

    path: str
    adapter: str | None
    adapter_scale: float
    n_ctx: int
    n_threads: int


class _LoadedModel:
    """A loaded ``Llama`` plus its chat template and stop strings."""

    def __init__(self, key: _LoadKey, template_source: str | None, stop: tuple[str, ...], label: str) -> None:
        llama_cpp = import_llama_cpp()
        try:
            with model_loading():
                self.llama = llama_cpp.Llama(
                    model_path=key.path,
                    n_ctx=key.n_ctx,
                    n_threads=key.n_threads,
                    n_threads_batch=key.n_threads,
                    lora_path=key.adapter,
                    lora_scale=key.adapter_scale,
                    verbose=False,
                )
        except (RuntimeError, ValueError, OSError) as exc:
            raise BackendError(f"llama.cpp could not load {label}: {exc}") from None
        source = template_source or self.llama.metadata.get("tokenizer.chat_template")
        if not source:
            raise ModelError(
                f"{label} has no chat template in its GGUF metadata; register it with "
                "`controlagent models add NAME PATH --chat-template FILE`"
            )
        self.template = model_template(self.llama, source)
        eos = token_text(self.llama, self.llama.token_eos())
        self.stop = [s for s in dict.fromkeys((*stop, eos)) if s]
        self._grammars: dict[str, Any] = {}

    def tokens(self, prompt: str) -> list[int]:
        """Tokenize a rendered prompt, with one BOS when the model wants one (:func:`prompt_tokens`)."""
        return prompt_tokens(self.llama, prompt)

    def grammar(self, schema: JsonSchema) -> Any:
        """The ``LlamaGrammar`` for `schema`, checked once by llama.cpp's own parser.

        llama-cpp-python hands a grammar that fails to parse to the sampler chain as a
        null pointer and the process dies with SIGSEGV, so each new grammar is parsed
        here first and a failure becomes a :class:`SchemaError`.
        """
        text = schema_to_gbnf(schema)
        if text not in self._grammars:
            low_level = import_llama_cpp().llama_cpp
            sampler = low_level.llama_sampler_init_grammar(self.llama._model.vocab, text.encode(), b"root")
            if not sampler:
                raise SchemaError(f"llama.cpp rejected the grammar generated for this schema:\n{text}")
            low_level.llama_sampler_free(sampler)
            self._grammars[text] = import_llama_cpp().LlamaGrammar.from_string(text, verbose=False)
        return self._grammars[text]

    def cached_prefix(self, tokens: list[int]) -> int:
        """Prompt tokens llama.cpp will take from its KV cache instead of evaluating."""
        llama = self.llama
        shared = llama.longest_token_prefix(llama._input_ids[: llama.n_tokens].tolist(), tokens)
        return min(shared, len(tokens) - 1)

    def close(self) -> None:
        self.llama.close()


# One model per process; loading, unloading and generating all hold this lock, so a
# model is never unloaded while another thread generates with it.
_model_lock = threading.RLock()
_cached: tuple[_LoadKey, _LoadedModel] | None = None


def _load(key: _LoadKey, template: str | None, stop: tuple[str, ...], label: str) -> _LoadedModel:
    """Return the process's loaded model for `key`, replacing any other one."""
    global _cached
    with _model_lock:
        if _cached is not None and _cached[0] == key:
            return _cached[1]
        release_models()
        loaded = _LoadedModel(key, template, stop, label)
        _cached = (key, loaded)
        return loaded


def release_models() -> None:
    """Unload the process's cached model, freeing its memory."""
    global _cached
    with _model_lock:
        if _cached is not None:
            _cached[1].close()
            _cached = None


# Unload before interpreter shutdown, when llama.cpp's own __del__ can no longer run cleanly.
atexit.register(release_models)


class LlamaCppBackend(ChatBackend):
    """Chat with a GGUF model in this process through llama.cpp.

    Parameters
    ----------
    model
        Registry name, GGUF path, or None for the registry default.
    adapter
        LoRA adapter: registry name (kind ``adapter``) or GGUF path; None for the
        registry's default adapter when its base is this model; ``"none"`` for none.
    adapter_scale
        Scale applied to the adapter.
    n_ctx
        Context length in tokens (capped at the model's trained context).
    n_threads
        CPU threads; None uses the physical cores that are not already busy
        (:func:`controlagent.llm.runtime.free_cores`).
    registry
        Registry to resolve names in; None loads the shipped and user registries.
    defaults, trace
        See :class:`~controlagent.llm.base.ChatBackend`.
    """

    name = "llamacpp"

    def __init__(
        self,
        model: str | Path | None = None,
        *,
        adapter: str | Path | None = None,
        adapter_scale: float = 1.0,
        n_ctx: int = 4096,
        n_threads: int | None = None,
        registry: Registry | None = None,
        defaults: ChatDefaults | None = None,
        trace: TraceSink | None = None,
    ) -> None:
        super().__init__(defaults=defaults, trace=trace)
        adapter_scale = check_adapter_scale(adapter_scale)
        registry = registry or load_registry()
        self.model = resolve_model(model, registry)
        if self.model.kind != "model":
            raise ModelError(f"{self.model.name!r} is a LoRA adapter; pass it as the adapter of its base model")
        check_model_file(self.model)  # what the GGUF metadata says, before llama.cpp sees the file
        self.adapter = self._adapter(adapter, registry)
        if self.model.context_length:
            n_ctx = min(n_ctx, self.model.context_length)
        self._key = _LoadKey(
            path=str(self.model.path),
            adapter=str(self.adapter.path) if self.adapter else None,
            adapter_scale=float(adapter_scale),
            n_ctx=int(n_ctx),
            n_threads=n_threads or free_cores(),
        )
        self._loaded()  # load now, so a broken file fails here and not mid-run

    def _adapter(self, adapter: str | Path | None, registry: Registry) -> ResolvedModel | None:
        """The named adapter; with none named, the registry's default adapter when it fits this model.

        ``"none"`` asks for the bare model.
        """
        adapter = chosen_adapter(adapter, self.model.name, registry)
        if adapter is None:
            return None
        resolved = resolve_model(adapter, registry)
        if str(adapter) in registry.entries and resolved.kind != "adapter":
            raise ModelError(f"{resolved.name!r} is a model, not a LoRA adapter")
        if resolved.base and resolved.base != self.model.name:
            raise ModelError(f"adapter {resolved.name!r} is for {resolved.base!r}, not {self.model.name!r}")
        check_adapter_file(resolved, self.model)
        return resolved

    def _loaded(self) -> _LoadedModel:
        return _load(self._key, self.model.chat_template, self.model.stop, repr(self.model.name))

    def load(self) -> bool:
        """Load the model now when another backend replaced it; True when it had to load."""
        with _model_lock:
            had = _cached is not None and _cached[0] == self._key
            self._loaded()
            return not had

    @property
    def model_id(self) -> str:
        return self.model.name + (f"+{self.adapter.name}" if self.adapter else "")

    @property
    def n_ctx(self) -> int:
        """The context length the model is loaded with."""
        return self._key.n_ctx

    def render_prompt(self, messages: Sequence[Mapping[str, Any]]) -> str:
        """The exact prompt text a chat call with `messages` feeds the model."""
        turns = self._request(messages, None, None, None, None).messages
        with _model_lock:
            return self._loaded().template.render(turns)

    def _complete(self, request: ChatRequest) -> Completion:
        with _model_lock:
            return self._generate(self._loaded(), request)

    def _generate(self, loaded: _LoadedModel, request: ChatRequest) -> Completion:
        """Run one completion on the loaded model (the caller holds the model lock)."""
        tokens = loaded.tokens(loaded.template.render(request.messages))
        room = self._key.n_ctx - len(tokens)
        if room < 1:
            return Completion(
                text="",
                finish_reason="error",
                prompt_tokens=len(tokens),
                completion_tokens=0,
                model=self.model_id,
                error=f"the prompt has {len(tokens)} tokens, more than the context of {self._key.n_ctx}",
            )
        grammar = loaded.grammar(request.schema) if request.schema is not None else None
        cached = loaded.cached_prefix(tokens)
        try:
            output = loaded.llama.create_completion(
                tokens,
                max_tokens=min(request.max_tokens, room),
                temperature=request.temperature,
                seed=request.seed,
                grammar=grammar,
                stop=loaded.stop,
            )
        except (RuntimeError, ValueError) as exc:
            raise BackendError(f"llama.cpp failed while generating: {exc}") from None
        choice, usage = output["choices"][0], output["usage"]
        return Completion(
            text=choice["text"],
            finish_reason=choice["finish_reason"] or "stop",
            prompt_tokens=usage["prompt_tokens"],
            completion_tokens=usage["completion_tokens"],
            model=self.model_id,
            cached_tokens=cached,
        )

    def close(self) -> None:
        """Unload the model if it is the process's cached one."""
        with _model_lock:
            if _cached is not None and _cached[0] == self._key:
                release_models()

    def __repr__(self) -> str:
        return f"LlamaCppBackend(model={self.model_id!r}, n_ctx={self._key.n_ctx}, n_threads={self._key.n_threads})"


def from_config(config: Any, trace: TraceSink | None = None) -> LlamaCppBackend:
    """Make a :class:`LlamaCppBackend` from an :class:`~controlagent.config.LLMConfig`."""
    return LlamaCppBackend(
        config.model,
        adapter=config.adapter,
        adapter_scale=config.adapter_scale,
        n_ctx=config.n_ctx,
        n_threads=config.n_threads,
        defaults=ChatDefaults(config.temperature, config.seed, config.max_tokens),
        trace=trace,
    )
