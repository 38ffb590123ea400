"""In-process llama.cpp backend (llama-cpp-python), with one loaded model per process.

The model stays loaded between calls (and between backends asking for the same model,
adapter and context size). Every completion is decoded by the model's batch decoder
(:mod:`controlagent.llm.batch`): one call at a time on its solo slot, or several
backends' calls together, each on a slot of its own (:meth:`LlamaCppBackend.use_slot`).
Each slot keeps the KV cache of its previous prompt and only evaluates the tokens after
the longest shared prefix: the agents' long, fixed system prompts are evaluated once.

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
from controlagent.llm.batch import BatchDecoder
from controlagent.llm.errors import BackendError, SchemaError
from controlagent.llm.grammar import schema_to_gbnf
from controlagent.llm.runtime import free_cores, import_llama_cpp, model_loading
from controlagent.llm.schema import JsonSchema
from controlagent.llm.chat_templates import model_template, prompt_tokens, token_text
from controlagent.catalog.config import check_adapter_scale
from controlagent.catalog.models import (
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
        self._decoder: BatchDecoder | None = None

    def tokens(self, prompt: str) -> list[int]:
        """Tokenize a rendered prompt, with one BOS when the model wants one (:func:`prompt_tokens`)."""
        return prompt_tokens(self.llama, prompt)

    def decoder(self, n_slots: int, n_ctx: int, n_threads: int) -> BatchDecoder:
        """The batch decoder with at least ``n_slots`` slots for batched backends, plus the solo slot.

        Made on first use; its last slot (:meth:`solo_slot`) is the one-call-at-a-time path.
        """
        if self._decoder is None or self._decoder.n_seq < n_slots + 1:
            if self._decoder is not None:
                self._decoder.close("the batch decoder was replaced by a larger one")
            self._decoder = BatchDecoder(self.llama, n_slots + 1, n_ctx, n_threads, self.stop)
        return self._decoder

    def drop_decoder(self, why: str) -> None:
        """Close the batch decoder (its callers get ``why`` as a :class:`BackendError`)."""
        if self._decoder is not None:
            self._decoder.close(why)
            self._decoder = None

    def grammar_text(self, schema: JsonSchema) -> str:
        """The GBNF text of `schema`, checked by llama.cpp's parser (see :meth:`grammar`)."""
        self.grammar(schema)
        return schema_to_gbnf(schema)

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

    def close(self) -> None:
        self.drop_decoder("the model was unloaded")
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
        self._slot: int | None = None
        self._n_seq = 1
        self._aborted: str | None = None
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

    def use_slot(self, slot: int | None, n_seq: int = 1) -> None:
        """Decode this backend's calls on ``slot`` of the model's shared batch decoder of ``n_seq`` slots.

        Backends on different slots answer concurrently (each from its own thread), decoded
        together (:mod:`controlagent.llm.batch`); None goes back to one call at a time.
        """
        if slot is not None and not 0 <= slot < n_seq:
            raise ValueError(f"slot must be within [0, {n_seq}), got {slot}")
        self._slot, self._n_seq, self._aborted = slot, n_seq, None

    def _complete(self, request: ChatRequest) -> Completion:
        if self._slot is not None:
            return self._decode(request, self._slot)
        with _model_lock:  # one solo call at a time, on the decoder's solo slot
            return self._decode(request, None)

    def abort(self, why: str) -> None:
        """Fail the batch decoder's calls in flight, and this backend's batched calls to come, with ``why``.

        For a stopped run; :meth:`use_slot` makes the backend usable again.
        """
        with _model_lock:
            self._aborted = why
            if _cached is not None and _cached[0] == self._key:
                _cached[1].drop_decoder(why)

    def _decode(self, request: ChatRequest, slot: int | None) -> Completion:
        """Run one completion on ``slot`` of the model's batch decoder (None: its solo slot).

        Every call goes through the decoder, alone or beside other slots' calls, so an
        answer does not depend on how many were decoded with it (:mod:`controlagent.llm.batch`).
        """
        with _model_lock:
            if slot is not None and self._aborted is not None:
                raise BackendError(self._aborted)
            loaded = self._loaded()
            tokens = loaded.tokens(loaded.template.render(request.messages))
            if self._key.n_ctx - len(tokens) < 1:
                return self._too_long(len(tokens))
            grammar = loaded.grammar_text(request.schema) if request.schema is not None else None
            decoder = loaded.decoder(self._n_seq if slot is not None else 0, self._key.n_ctx, self._key.n_threads)
        out = decoder.complete(decoder.n_seq - 1 if slot is None else slot, tokens, grammar=grammar,
                               temperature=request.temperature, seed=request.seed, max_tokens=request.max_tokens)
        return Completion(text=out.text, finish_reason=out.finish_reason, prompt_tokens=out.prompt_tokens,
                          completion_tokens=out.completion_tokens, model=self.model_id,
                          cached_tokens=out.cached_tokens)

    def _too_long(self, n_tokens: int) -> Completion:
        return Completion(
            text="",
            finish_reason="error",
            prompt_tokens=n_tokens,
            completion_tokens=0,
            model=self.model_id,
            error=f"the prompt has {n_tokens} tokens, more than the context of {self._key.n_ctx}",
        )

    def close(self) -> None:
        """Unload the model if it is the process's cached one."""
        with _model_lock:
            if _cached is not None and _cached[0] == self._key:
                release_models()

    def __repr__(self) -> str:
        return f"LlamaCppBackend(model={self.model_id!r}, n_ctx={self._key.n_ctx}, n_threads={self._key.n_threads})"


def from_config(config: Any, trace: TraceSink | None = None) -> LlamaCppBackend:
    """Make a :class:`LlamaCppBackend` from an :class:`~controlagent.catalog.config.LLMConfig`."""
    return LlamaCppBackend(
        config.model,
        adapter=config.adapter,
        adapter_scale=config.adapter_scale,
        n_ctx=config.n_ctx,
        n_threads=config.n_threads,
        defaults=ChatDefaults(config.temperature, config.seed, config.max_tokens),
        trace=trace,
    )
