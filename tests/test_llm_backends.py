"""The same behaviour checks against both real backends: in-process llama.cpp and HTTP.

Each test runs the real embedded model (SmolLM2-135M) once through llama-cpp-python
in this process and once through a local llama.cpp server over HTTP.
"""


from __future__ import annotations

from typing import Any

import pytest
from llm_fixtures import DESIGN_MESSAGES, DESIGN_SCHEMA

from controlagent.llm.schema import validate

pytestmark = pytest.mark.llm


@pytest.fixture(params=["llamacpp", "openai-http"])
def backend(request: pytest.FixtureRequest) -> Any:
    """Each real backend in turn."""
    return request.getfixturevalue("local_backend" if request.param == "llamacpp" else "server_backend")


def test_schema_constrained_answer_parses_and_validates(backend: Any) -> None:
    result = backend.chat(DESIGN_MESSAGES, schema=DESIGN_SCHEMA, temperature=0.0, seed=1, max_tokens=512)
    assert result.finish_reason == "stop", result
    assert result.ok, result.error
    assert validate(result.parsed, DESIGN_SCHEMA) == []
    assert 2 <= len(result.parsed["parameter"]) <= 3
    assert result.prompt_tokens > 20 and result.completion_tokens > 0
    assert result.wall_s > 0


def test_same_seed_same_answer_at_high_temperature(backend: Any) -> None:
    first = backend.chat(DESIGN_MESSAGES, schema=DESIGN_SCHEMA, temperature=0.8, seed=1234, max_tokens=120)
    second = backend.chat(DESIGN_MESSAGES, schema=DESIGN_SCHEMA, temperature=0.8, seed=1234, max_tokens=120)
    assert first.text == second.text
    assert first.parsed == second.parsed


def test_seed_changes_the_sample(backend: Any) -> None:
    answers = {backend.chat(DESIGN_MESSAGES, temperature=1.0, seed=seed, max_tokens=24).text for seed in (1, 2, 3)}
    assert len(answers) > 1


def test_truncated_answer_is_reported_not_raised(backend: Any) -> None:
    result = backend.chat(DESIGN_MESSAGES, schema=DESIGN_SCHEMA, temperature=0.0, seed=1, max_tokens=6)
    assert result.finish_reason == "length"
    assert result.parsed is None
    assert not result.ok
    assert "truncated" in result.error and "invalid JSON" in result.error
    assert result.completion_tokens == 6


def test_plain_chat_without_schema(backend: Any) -> None:
    result = backend.chat([{"role": "user", "content": "Say hello."}], temperature=0.0, seed=1, max_tokens=16)
    assert result.parsed is None
    assert result.text.strip()
    assert result.finish_reason in ("stop", "length")
