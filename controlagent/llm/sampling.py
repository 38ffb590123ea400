"""One answer's token sampler, with the answer's grammar applied to only as many tokens as the draw can reach.

The chain is llama-cpp-python's ``create_completion`` one: the answer's grammar, then
top-k 40, typical 1, top-p 0.95, min-p 0.05, the temperature and a seeded draw (or the
most likely token at temperature 0). Applying the grammar to the whole 49,152-token
vocabulary before every draw cost about 15 ms a token, single-threaded, more than a
decode of eight answers together. The draw only ever reaches the 40 most likely tokens
the grammar allows, and of those only the ones top-p and min-p keep, so the tokens are
checked in order of their logits, a block at a time, until what the draw can pick is
settled (:func:`settled`); the draw is then the one the whole chain would make. When
it cannot be settled early the whole vocabulary is checked, as before.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Sampling settings of llama-cpp-python's ``create_completion`` defaults.
TOP_K, TYPICAL_P, TOP_P, MIN_P, PENALTY_LAST_N = 40, 1.0, 0.95, 0.05, 64
#: llama.cpp's ``llama_token_data`` (token id, logit, probability) as a numpy record.
TOKEN_DATA = np.dtype([("id", np.intc), ("logit", np.single), ("p", np.single)])
#: How many of the most likely tokens each round checks against the grammar (then all of them).
BLOCKS = (64, 512, 4096)
#: Relative slack on the top-p sums, so that float32 rounding in llama.cpp cannot move the cut.
SLACK = 1e-4


@dataclass
class Sampler:
    """One request's sampler: the chain after the grammar, the grammar, and how many tokens it keeps (k)."""

    chain: Any
    grammar: Any | None
    k: int


def make_sampler(lib: Any, vocab: Any, n_vocab: int, grammar: str | None, temperature: float, seed: int) -> Sampler:
    """The :class:`Sampler` of one request (raises ValueError when llama.cpp rejects the grammar)."""
    g = None
    if grammar is not None:
        g = lib.llama_sampler_init_grammar(vocab, grammar.encode("utf-8"), b"root")
        if not g:
            raise ValueError("llama.cpp rejected the answer's grammar")
    chain = lib.llama_sampler_chain_init(lib.llama_sampler_chain_default_params())
    parts = [lib.llama_sampler_init_penalties(n_vocab, PENALTY_LAST_N, 1.0, 0.0, 0.0)]  # no-op settings
    if temperature == 0.0:
        parts.append(lib.llama_sampler_init_greedy())
    else:
        parts += [lib.llama_sampler_init_top_k(TOP_K), lib.llama_sampler_init_typical(TYPICAL_P, 1),
                  lib.llama_sampler_init_top_p(TOP_P, 1), lib.llama_sampler_init_min_p(MIN_P, 1),
                  lib.llama_sampler_init_temp(temperature), lib.llama_sampler_init_dist(seed)]
    for part in parts:
        lib.llama_sampler_chain_add(chain, part)
    return Sampler(chain, g, 1 if temperature == 0.0 else TOP_K)


def free_sampler(lib: Any, sampler: Sampler) -> None:
    """Free a sampler's llama.cpp objects."""
    lib.llama_sampler_free(sampler.chain)
    if sampler.grammar is not None:
        lib.llama_sampler_free(sampler.grammar)


def _cut(found: np.ndarray, total: float) -> int:
    """Tokens top-p keeps of ``found`` (sorted, as weights of the largest) when all weights sum to ``total``."""
    reached = np.nonzero(np.cumsum(found) >= TOP_P * total)[0]
    return int(reached[0]) + 1 if reached.size else len(found) + 1


def settled(found: np.ndarray, unseen: int, bound: float) -> bool:
    """Whether top-p and min-p keep the same tokens whatever ``unseen`` more tokens below ``bound`` hold.

    ``found`` are the logits, in descending order, of the tokens the grammar allows among
    those checked so far; at most ``unseen`` allowed tokens are unchecked, each with a
    logit of at most ``bound``. They cannot survive min-p when ``bound`` is below its
    threshold; they can only move top-p's cut by the weight they add to its sum.

    >>> settled(np.array([5.0, 1.0]), 38, -20.0), settled(np.array([5.0, 4.9]), 38, 4.0)
    (True, False)
    """
    if len(found) == 0:
        return False
    top = float(found[0])
    floor = top + math.log(MIN_P)
    if bound >= floor - 1e-3:
        return False
    weights = np.exp(found.astype(np.float64) - top)
    keep = int(np.count_nonzero(found >= floor))  # what min-p keeps of the found tokens
    low = weights.sum()
    high = low + unseen * math.exp(bound - top)
    return min(_cut(weights, low * (1 - SLACK)), keep) == min(_cut(weights, high * (1 + SLACK)), keep)


def _block(lib: Any, grammar: Any, ids: np.ndarray, logits: np.ndarray) -> np.ndarray:
    """The ids among ``ids`` the grammar allows now, in their given order."""
    data = np.empty(len(ids), TOKEN_DATA)
    data["id"], data["logit"], data["p"] = ids, logits[ids], 0.0
    arr = lib.llama_token_data_array(data.ctypes.data_as(lib.llama_token_data_p), len(ids), -1, False)
    lib.llama_sampler_apply(grammar, ctypes.byref(arr))
    return ids[np.isfinite(data["logit"])]


def sample(lib: Any, ctx: Any, n_vocab: int, sampler: Sampler, index: int) -> int:
    """The next token from the logits of batch row ``index``, as the whole chain would draw it; both samplers take it."""
    if sampler.grammar is None:
        return int(lib.llama_sampler_sample(sampler.chain, ctx, index))
    logits = np.ctypeslib.as_array(lib.llama_get_logits_ith(ctx, index), shape=(n_vocab,))
    allowed: list[np.ndarray] = []
    n_allowed, done = 0, 0
    for size in (*BLOCKS, n_vocab):
        size = min(size, n_vocab)
        top = np.argpartition(-logits, size - 1)[:size] if size < n_vocab else np.arange(n_vocab)
        order = top[np.argsort(-logits[top], kind="stable")]
        fresh = _block(lib, sampler.grammar, order[done:], logits)
        allowed.append(fresh)
        n_allowed += len(fresh)
        done = size
        if n_allowed >= sampler.k or size == n_vocab:
            break
        found = logits[np.concatenate(allowed)]
        if settled(found, sampler.k - n_allowed, float(logits[order[-1]])):
            break
    ids = np.concatenate(allowed)[:sampler.k]
    if len(ids) == 0:
        raise RuntimeError("the answer's grammar allows no token here")
    data = np.empty(len(ids), TOKEN_DATA)
    data["id"], data["logit"], data["p"] = ids, logits[ids], 0.0
    arr = lib.llama_token_data_array(data.ctypes.data_as(lib.llama_token_data_p), len(ids), -1, True)
    lib.llama_sampler_apply(sampler.chain, ctypes.byref(arr))
    token = int(arr.data[arr.selected].id)
    lib.llama_sampler_accept(sampler.grammar, token)
    lib.llama_sampler_accept(sampler.chain, token)
    return token
