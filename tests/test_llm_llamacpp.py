"""The in-process llama.cpp backend: prompts, templates, model cache, KV reuse, LoRA."""


from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from llm_fixtures import DESIGN_MESSAGES, DESIGN_SCHEMA, RAMBLING_MESSAGES, SMOLLM2, needs_llama_cpp, write_lora

from controlagent.llm.errors import LLMError, SchemaError
from controlagent.llm.llamacpp import LlamaCppBackend
from controlagent.llm.runtime import extra_buffers_enabled, physical_cores
from controlagent.catalog.models import ModelError, add_model

SAY_HELLO = [{"role": "user", "content": "Say hello."}]


def template(source: str) -> Any:
    needs_llama_cpp()
    from controlagent.llm.chat_templates import ChatTemplate

    return ChatTemplate(source)


def test_physical_cores_is_positive() -> None:
    assert physical_cores() >= 1


@pytest.mark.parametrize("setting, expected", [("0", False), ("1", True)])
def test_extra_buffers_can_be_forced(monkeypatch: pytest.MonkeyPatch, setting: str, expected: bool) -> None:
    monkeypatch.setenv("CONTROLAGENT_LLAMA_EXTRA_BUFFERS", setting)
    assert extra_buffers_enabled() is expected


DROPS_SYSTEM = (
    "{% for m in messages %}{% if m['role'] != 'system' %}<{{ m['role'] }}>{{ m['content'] }}</s>{% endif %}"
    "{% endfor %}{% if add_generation_prompt %}<assistant>{% endif %}"
)
RAISES_ON_SYSTEM = (
    "{% for m in messages %}{% if m['role'] == 'system' %}{{ raise_exception('System role not supported') }}"
    "{% endif %}<{{ m['role'] }}>{{ m['content'] }}</s>{% endfor %}{% if add_generation_prompt %}<assistant>{% endif %}"
)
MESSAGES = [
    {"role": "system", "content": "SYSTEM-RULES"},
    {"role": "user", "content": "first question"},
    {"role": "assistant", "content": "an answer"},
    {"role": "user", "content": "second question"},
]


@pytest.mark.llm
@pytest.mark.parametrize("setting, shown", [("", False), ("1", True)])
def test_llama_cpp_warnings_stay_off_the_terminal_unless_asked(setting: str, shown: bool) -> None:
    """A vocabulary-only load makes llama.cpp warn (no training context); only errors pass by default."""
    import os
    import subprocess
    import sys

    needs_llama_cpp()
    code = f"from controlagent.finetune.prompt import PromptRenderer; PromptRenderer({SMOLLM2!r}).close()"
    env = {**os.environ, "CONTROLAGENT_LLAMA_LOG": setting}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert ("llama_context" in done.stderr or "llama_model_load" in done.stderr) is shown, done.stderr[-2000:]
    if not shown:
        assert done.stderr == ""


@pytest.mark.parametrize("source", [DROPS_SYSTEM, RAISES_ON_SYSTEM])
def test_system_text_is_folded_into_first_user_turn(source: str) -> None:
    prompt = template(source).render(MESSAGES)
    assert (
        prompt == "<user>SYSTEM-RULES\n\nfirst question</s><assistant>an answer</s><user>second question</s><assistant>"
    )


def test_template_that_loses_user_content_is_refused() -> None:
    with pytest.raises(LLMError, match="drops the content"):
        template("{{ messages[-1]['content'] }}").render(MESSAGES)


def test_shipped_gemma_template_keeps_the_system_message() -> None:
    from controlagent.catalog.models import chat_template_text, load_registry

    source = chat_template_text(load_registry().get("gemma-3-270m"))
    assert source is not None
    prompt = template(source).render(MESSAGES)
    assert prompt == (
        "<start_of_turn>user\nSYSTEM-RULES\n\nfirst question<end_of_turn>\n"
        "<start_of_turn>model\nan answer<end_of_turn>\n"
        "<start_of_turn>user\nsecond question<end_of_turn>\n<start_of_turn>model\n"
    )


@pytest.mark.llm
def test_system_message_reaches_the_prompt(local_backend: LlamaCppBackend) -> None:
    prompt = local_backend.render_prompt(DESIGN_MESSAGES)
    assert DESIGN_MESSAGES[0]["content"] in prompt and DESIGN_MESSAGES[1]["content"] in prompt
    assert prompt.endswith("<|im_start|>assistant\n")


@pytest.mark.llm
def test_bounded_grammar_ends_the_answer_within_its_bound(local_backend: LlamaCppBackend) -> None:
    schema = {**DESIGN_SCHEMA, "properties": {**DESIGN_SCHEMA["properties"], "design": {"type": "string", "maxLength": 40}}}
    result = local_backend.chat(RAMBLING_MESSAGES, schema=schema, temperature=0.0, seed=1, max_tokens=160)
    assert result.ok, result
    assert len(result.parsed["design"]) <= 40


@pytest.mark.llm
def test_backends_share_the_loaded_model(local_backend: LlamaCppBackend) -> None:
    # the same thread count: left out, it follows the load average, which other work moves
    again = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter="none", n_threads=local_backend._key.n_threads)
    assert again._loaded() is local_backend._loaded()
    assert again.model_id == SMOLLM2


@pytest.mark.llm
def test_shared_prefix_is_served_from_the_kv_cache(local_backend: LlamaCppBackend) -> None:
    system = {"role": "system", "content": "You are a control engineer. " * 40}
    first = local_backend.chat([system, {"role": "user", "content": "Name one controller."}], max_tokens=4)
    second = local_backend.chat([system, {"role": "user", "content": "Name a plant."}], max_tokens=4)
    assert first.prompt_tokens > 200
    assert second.cached_tokens >= 200
    assert second.cached_tokens < second.prompt_tokens


@pytest.mark.llm
def test_prompt_longer_than_context_is_an_error_result(local_backend: LlamaCppBackend) -> None:
    result = local_backend.chat([{"role": "user", "content": "word " * 2500}], max_tokens=4)
    assert result.finish_reason == "error" and "more than the context" in result.error


@pytest.mark.llm
def test_bad_arguments_raise(local_backend: LlamaCppBackend) -> None:
    with pytest.raises(LLMError, match="role"):
        local_backend.chat([{"role": "robot", "content": "x"}])
    with pytest.raises(LLMError, match="at least one message"):
        local_backend.chat([])
    with pytest.raises(LLMError, match="temperature"):
        local_backend.chat(SAY_HELLO, temperature=-1)


@pytest.mark.llm
def test_lora_adapter_is_applied(local_backend: LlamaCppBackend, isolated_home: Path) -> None:
    base = local_backend.chat(SAY_HELLO, temperature=0.0, max_tokens=12).text
    neutral = write_lora(isolated_home / "neutral.gguf", strength=0.0)
    strong = write_lora(isolated_home / "strong.gguf", strength=0.5)
    add_model("neutral-lora", neutral, adapter_for=SMOLLM2)
    by_name = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter="neutral-lora")
    assert by_name.model_id == f"{SMOLLM2}+neutral-lora"
    assert by_name.chat(SAY_HELLO, temperature=0.0, max_tokens=12).text == base
    changed = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter=str(strong))
    assert changed.chat(SAY_HELLO, temperature=0.0, max_tokens=12).text != base
    switched_off = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter=str(strong), adapter_scale=0.0)
    assert switched_off.chat(SAY_HELLO, temperature=0.0, max_tokens=12).text == base


@pytest.mark.llm
def test_adapter_for_another_model_is_refused(local_backend: LlamaCppBackend, isolated_home: Path) -> None:
    add_model("gemma-lora", write_lora(isolated_home / "g.gguf", strength=0.0), adapter_for="gemma-3-270m")
    with pytest.raises(ModelError, match="is for 'gemma-3-270m'"):
        LlamaCppBackend(SMOLLM2, adapter="gemma-lora")
    with pytest.raises(ModelError, match="LoRA adapter"):
        LlamaCppBackend("gemma-lora")


@pytest.mark.llm
def test_a_grammar_llama_cpp_rejects_is_an_error_not_a_crash(
    local_backend: LlamaCppBackend, monkeypatch: pytest.MonkeyPatch
) -> None:
    import controlagent.llm.llamacpp as module

    monkeypatch.setattr(module, "schema_to_gbnf", lambda schema: 'root ::= "a" missing-rule\n')
    with pytest.raises(SchemaError, match="rejected the grammar"):
        local_backend.chat(SAY_HELLO, schema={"type": "boolean"}, max_tokens=4)
