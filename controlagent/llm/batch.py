"""Several chat completions decoded together: one llama.cpp context, one sequence per slot.

The design loop asks one question at a time, and a 135M-parameter model on two cores
spends most of each answer waiting on one-token decodes that leave the matrix kernels
idle. :class:`BatchDecoder` lets several design loops (threads, one per slot) share a
context with ``n_seq_max`` sequences: every step decodes the next token of every
answer in flight in one ``llama_decode`` (a newly arrived prompt gets steps of its own).

What each answer depends on is kept to its own request: every slot is a sequence of
its own in a non-unified KV cache (attention sees only that sequence), every request
has its own sampler (:mod:`controlagent.llm.sampling`: llama-cpp-python's
``create_completion`` chain, its draw seeded by the request's seed).

The matrix kernels of llama.cpp's CPU backend compute a one-token decode another way
than a decode of two or more tokens (we measured logits up to 0.6 apart, 3 at the
sampling temperature 0.2), while with two or more tokens a token's logits did not
depend on the thread count, nor (but for rare last bits, ``docs/controleval.md``) on
the other tokens of the batch. So a step that would decode a single token decodes a
pad token beside it, in a sequence of its own that is cleared after each step, and an
answer is decoded the same way whether it ran alone or beside others.

Each slot keeps the tokens already in its KV cache, so a request that starts like the
slot's previous one (the same system prompt, the same task's growing memory) decodes
only what is new, as the one-at-a-time backend does.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from controlagent.llm.errors import BackendError
from controlagent.llm.runtime import import_llama_cpp
from controlagent.llm.sampling import Sampler, free_sampler, make_sampler, sample


@dataclass
class Decoded:
    """What one request produced: the answer's tokens and text, and why it stopped."""

    text: str
    finish_reason: str
    prompt_tokens: int
    completion_tokens: int
    cached_tokens: int


@dataclass
class _Job:
    """One request in flight on one slot."""

    slot: int
    prompt: list[int]
    max_tokens: int
    sampler: Sampler
    feed: list[int] = field(default_factory=list)
    out: list[int] = field(default_factory=list)
    text: bytes = b""
    cached: int = 0
    finish: str | None = None
    error: str | None = None
    done: threading.Event = field(default_factory=threading.Event)


def common_prefix(a: Sequence[int], b: Sequence[int]) -> int:
    """Length of the longest common prefix of two token lists.

    >>> common_prefix([1, 2, 3], [1, 2, 4, 5]), common_prefix([], [1])
    (2, 0)
    """
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n


class BatchDecoder:
    """Decode the requests of ``n_seq`` slots together on one context of a loaded ``Llama``.

    Parameters
    ----------
    llama
        The loaded ``llama_cpp.Llama`` (its model weights and LoRA adapter are shared).
    n_seq
        Slots (sequences); slot ``i`` is used by one caller at a time.
    n_ctx_seq
        Context of each slot in tokens (the one-at-a-time backend's context).
    n_threads
        CPU threads of the decodes.
    stop
        Stop strings besides the model's end-of-generation tokens.
    """

    def __init__(self, llama: Any, n_seq: int, n_ctx_seq: int, n_threads: int, stop: Sequence[str]) -> None:
        if n_seq < 1:
            raise ValueError(f"n_seq must be at least 1, got {n_seq}")
        self.lib = import_llama_cpp().llama_cpp
        self.llama, self.n_seq, self.n_ctx_seq = llama, n_seq, n_ctx_seq
        self.stop = [s.encode("utf-8") for s in stop if s]
        params = type(llama.context_params).from_buffer_copy(llama.context_params)
        self.pad_seq = n_seq  # the sequence of the pad token (see the module docstring)
        params.n_ctx = n_ctx_seq * (n_seq + 1)
        params.n_seq_max = n_seq + 1
        params.kv_unified = False  # every sequence attends only to its own cells
        params.n_batch = max(params.n_ubatch, n_seq + 1)
        self.n_ubatch = params.n_ubatch
        params.n_threads = params.n_threads_batch = n_threads
        self.ctx = self.lib.llama_init_from_model(llama._model.model, params)
        if not self.ctx:
            raise BackendError(f"llama.cpp could not make a context of {n_seq} sequences x {n_ctx_seq} tokens")
        adapter = getattr(llama, "_lora_adapter", None)
        if adapter is not None:
            adapters = (self.lib.llama_adapter_lora_p_ctypes * 1)(adapter)
            scales = (ctypes.c_float * 1)(llama.lora_scale)
            if self.lib.llama_set_adapters_lora(self.ctx, adapters, 1, scales):
                self.lib.llama_free(self.ctx)
                raise BackendError("llama.cpp could not apply the LoRA adapter to the batch context")
        self.memory = self.lib.llama_get_memory(self.ctx)
        self.vocab = self.lib.llama_model_get_vocab(llama._model.model)
        self.n_vocab = llama.n_vocab()
        self.pad_token = max(0, llama.token_bos())
        self.batch = self.lib.llama_batch_init(params.n_batch, 0, 1)
        self.cache: list[list[int]] = [[] for _ in range(n_seq)]  # tokens in each slot's KV cells
        self.busy: set[int] = set()
        self.pending: list[_Job] = []
        self.active: list[_Job] = []
        self.closed: str | None = None
        self.cond = threading.Condition()
        self.steps = 0
        self.decoded_tokens = 0
        self.thread = threading.Thread(target=self._loop, daemon=True, name="llama-batch")
        self.thread.start()

    # ------------------------------------------------------------------ callers

    def sampler(self, grammar: str | None, temperature: float, seed: int) -> Sampler:
        """The request's :class:`~controlagent.llm.sampling.Sampler` (the caller owns it until submitted)."""
        try:
            return make_sampler(self.lib, self.vocab, self.n_vocab, grammar, temperature, seed)
        except ValueError as exc:
            raise BackendError(str(exc)) from None

    def complete(self, slot: int, prompt: Sequence[int], *, grammar: str | None, temperature: float, seed: int,
                 max_tokens: int) -> Decoded:
        """Decode one answer to ``prompt`` on ``slot`` (blocks until it is done, beside the other slots')."""
        if not 0 <= slot < self.n_seq:
            raise ValueError(f"slot must be within [0, {self.n_seq}), got {slot}")
        if not prompt or len(prompt) >= self.n_ctx_seq:
            raise BackendError(f"a prompt of {len(prompt)} tokens does not fit a slot of {self.n_ctx_seq}")
        job = _Job(slot, list(prompt), max(1, min(max_tokens, self.n_ctx_seq - len(prompt))),
                   self.sampler(grammar, temperature, seed))
        with self.cond:
            if self.closed is not None:
                free_sampler(self.lib, job.sampler)
                raise BackendError(self.closed)
            if slot in self.busy:
                free_sampler(self.lib, job.sampler)
                raise BackendError(f"slot {slot} already has a request in flight")
            self.busy.add(slot)
            self.pending.append(job)
            self.cond.notify_all()
        job.done.wait()
        if job.error is not None:
            raise BackendError(job.error)
        return Decoded(job.text.decode("utf-8", errors="ignore"), job.finish or "stop", len(job.prompt),
                       len(job.out), job.cached)

    def close(self, why: str = "the model was unloaded") -> None:
        """Fail every request in flight or to come with ``why``, stop the decode thread, free the context."""
        with self.cond:
            if self.closed is None:
                self.closed = why
            self.cond.notify_all()
        if self.thread is not threading.current_thread():
            self.thread.join()
        with self.cond:
            if self.ctx is not None:
                self.lib.llama_batch_free(self.batch)
                self.lib.llama_free(self.ctx)
                self.ctx = None

    # ------------------------------------------------------------------ the decode thread

    def _loop(self) -> None:
        while True:
            with self.cond:
                while self.closed is None and not self.pending and not self.active:
                    self.cond.wait()
                if self.closed is not None:
                    for job in self.pending + self.active:
                        self._finish(job, error=self.closed)
                    self.pending, self.active = [], []
                    return
                for job in self.pending:
                    self._admit(job)
                self.active += self.pending
                self.pending = []
                jobs = list(self.active)
            try:
                self._step(jobs)
            except Exception as exc:  # noqa: BLE001 - a failed decode fails its requests, never the thread
                for job in jobs:
                    self._finish(job, error=f"llama.cpp failed while decoding: {exc}")
            with self.cond:
                self.active = [j for j in self.active if not j.done.is_set()]

    def _admit(self, job: _Job) -> None:
        """Reuse the slot's cached prefix; what is left of the prompt is fed next."""
        cache = self.cache[job.slot]
        keep = min(common_prefix(cache, job.prompt), len(job.prompt) - 1)  # the last prompt token gives the logits
        self.lib.llama_memory_seq_rm(self.memory, job.slot, keep, -1)
        del cache[keep:]
        job.cached = keep
        job.feed = job.prompt[keep:]

    def _step(self, jobs: list[_Job]) -> None:
        """One ``llama_decode``, then one sampled token for each job whose prompt is all in.

        A step is either a piece of one job's prompt (at least two tokens, at most one
        micro-batch) or the single next token of every job that has one, with the pad
        token beside a lone one: llama.cpp then never splits a step into a one-token
        micro-batch, the other way of computing (see the module docstring).
        """
        prefill = next((j for j in jobs if len(j.feed) >= 2), None)
        if prefill is not None:
            left = len(prefill.feed)
            take = min(left, self.n_ubatch)
            if left - take == 1:  # never leave a single token for a piece of its own
                take -= 1
            fed = [(prefill, prefill.feed[:take])]
        else:
            fed = [(j, j.feed) for j in jobs if j.feed]
        if not fed:
            return
        b, logits = self.batch, {}
        b.n_tokens = 0
        for job, take in fed:
            pos = len(self.cache[job.slot])
            last = len(take) == len(job.feed)
            for i, token in enumerate(take):
                self._add(token, pos + i, job.slot, last and i == len(take) - 1)
            if last:
                logits[id(job)] = b.n_tokens - 1
        padded = b.n_tokens == 1
        if padded:
            self._add(self.pad_token, 0, self.pad_seq, False)
        rc = self.lib.llama_decode(self.ctx, b)
        b.n_tokens = 0
        if padded:
            self.lib.llama_memory_seq_rm(self.memory, self.pad_seq, -1, -1)
        if rc != 0:
            for job, _ in fed:
                self._finish(job, error=f"llama.cpp could not decode the batch (code {rc})")
            return
        self.steps += 1
        self.decoded_tokens += sum(len(t) for _, t in fed)
        for job, take in fed:
            self.cache[job.slot] += take
            job.feed = job.feed[len(take):]
            if id(job) in logits:
                self._sampled(job, sample(self.lib, self.ctx, self.n_vocab, job.sampler, logits[id(job)]))

    def _add(self, token: int, pos: int, seq: int, logits: bool) -> None:
        b = self.batch
        n = b.n_tokens
        b.token[n], b.pos[n], b.n_seq_id[n], b.logits[n] = token, pos, 1, logits
        b.seq_id[n][0] = seq
        b.n_tokens = n + 1

    def _sampled(self, job: _Job, token: int) -> None:
        """Take one sampled token: stop at an end-of-generation token, a stop string or the token limit."""
        if self.lib.llama_vocab_is_eog(self.vocab, token):
            self._finish(job, finish="stop")
            return
        job.out.append(token)
        job.text += self._piece(token)
        for s in self.stop:
            at = job.text.find(s)
            if at >= 0:
                job.text = job.text[:at]
                self._finish(job, finish="stop")
                return
        if len(job.out) >= job.max_tokens:
            self._finish(job, finish="length")
            return
        job.feed = [token]

    def _piece(self, token: int) -> bytes:
        buf = ctypes.create_string_buffer(64)
        n = self.lib.llama_token_to_piece(self.vocab, token, buf, len(buf), 0, False)
        if n < 0:
            buf = ctypes.create_string_buffer(-n)
            n = self.lib.llama_token_to_piece(self.vocab, token, buf, len(buf), 0, False)
        return buf.raw[:n]

    def _finish(self, job: _Job, *, finish: str | None = None, error: str | None = None) -> None:
        if job.done.is_set():
            return
        job.finish, job.error = finish, error
        free_sampler(self.lib, job.sampler)
        with self.cond:
            self.busy.discard(job.slot)
        job.done.set()
