"""The sampler's early grammar stop keeps exactly what the whole chain keeps (controlagent/llm/sampling.py)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from llm_fixtures import DESIGN_MESSAGES, DESIGN_SCHEMA

from controlagent.llm.sampling import MIN_P, TOP_K, TOP_P, settled


def kept(allowed: np.ndarray) -> np.ndarray:
    """What top-k 40, top-p 0.95 and min-p 0.05 keep of every allowed logit (llama.cpp's order of steps)."""
    top = np.sort(allowed)[::-1][:TOP_K]
    p = np.exp(top - top[0])
    p /= p.sum()
    cut = int(np.nonzero(np.cumsum(p) >= TOP_P)[0][0]) + 1 if (np.cumsum(p) >= TOP_P).any() else len(top)
    top = top[:cut]
    return top[top >= top[0] + math.log(MIN_P)]


@settings(max_examples=400, deadline=None)
@given(st.lists(st.floats(-30, 30), min_size=1, max_size=60), st.lists(st.floats(0, 40), max_size=60),
       st.floats(0, 40))
def test_a_settled_draw_keeps_what_the_whole_chain_keeps(found: list[float], drops: list[float], gap: float) -> None:
    found_desc = np.sort(np.array(found))[::-1][:TOP_K]
    bound = float(found_desc[-1]) - gap  # every unchecked allowed token lies at or below it
    unseen = np.array([bound - d for d in drops])[: TOP_K - len(found_desc)]
    if settled(found_desc, TOP_K - len(found_desc), bound):
        whole = kept(np.concatenate([found_desc, unseen]))
        early = kept(found_desc)
        assert len(whole) == len(early) and np.allclose(whole, early)


def test_a_flat_top_is_not_settled_and_a_sharp_one_is() -> None:
    assert settled(np.array([3.0, -9.0]), 38, -12.0)
    assert not settled(np.array([3.0, 2.9]), 38, 2.5)  # unchecked tokens could still pass min-p
    assert not settled(np.array([]), 40, -50.0)


@pytest.mark.llm
def test_answers_are_those_of_the_grammar_applied_to_every_token(local_backend: Any, monkeypatch: Any) -> None:
    """The block-wise grammar check draws what applying the grammar to the whole vocabulary draws."""
    import controlagent.llm.sampling as sampling

    calls = [{"messages": DESIGN_MESSAGES, "schema": DESIGN_SCHEMA, "seed": s, "temperature": t}
             for s in (1, 7, 23) for t in (0.0, 0.9, 2.0)]
    early = [local_backend.chat(**c).text for c in calls]
    monkeypatch.setattr(sampling, "BLOCKS", ())  # the grammar over all 49,152 tokens before each draw
    whole = [local_backend.chat(**c).text for c in calls]
    assert early == whole
    assert len(set(whole)) > 3  # the seeds and temperatures do sample different answers
