"""Speed of the embedded model through controlagent's llama.cpp backend, on this machine.

Prints prompt and generation throughput, the effect of the KV cache on a second call
that shares a ~1,000-token prefix with the first, and the overhead of our wrapper
(template rendering, tokenizing, grammar, parsing, validation) over a bare
llama-cpp-python call doing the same work.

Run: ``python bench/llm_speed.py [--model NAME|PATH] [--repeats N]``. It writes nothing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

from controlagent.agents.specs import AGENTS
from controlagent.llm.base import Message
from controlagent.llm.grammar import schema_to_gbnf
from controlagent.llm.llamacpp import LlamaCppBackend
from controlagent.llm.runtime import extra_buffers_enabled, import_llama_cpp
from controlagent.llm.schema import parse_answer, validate

SCHEMA = AGENTS[1].schema()  # the schema a first-order agent asks for
PREFIX = (
    "You are a control engineer designing loop-shaping controllers. For every plant you "
    "check stability margins, bandwidth, overshoot and settling time before answering. "
)


def timed(call: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    value = call()
    return time.perf_counter() - start, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="registry name or GGUF path (default: embedded model)")
    parser.add_argument("--repeats", type=int, default=5, help="repetitions of each overhead measurement")
    args = parser.parse_args()

    backend = LlamaCppBackend(args.model, n_ctx=4096)
    loaded = backend._loaded()
    llama = loaded.llama
    llama_cpp = import_llama_cpp()
    print(f"model {backend.model_id}  llama-cpp-python {llama_cpp.__version__}  n_ctx {backend.n_ctx}")
    print(
        f"threads {backend._key.n_threads}  extra buffer types {'on' if extra_buffers_enabled() else 'off'}  "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}  GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT')}"
    )

    system = Message(role="system", content=PREFIX * 33)
    prefix_tokens = len(loaded.tokens(loaded.template.render([system])))

    # Prompt throughput: a cold ~1,000-token prompt, one generated token.
    prompt = loaded.tokens(loaded.template.render([system, Message(role="user", content="Ready?")]))
    rates = []
    for _ in range(3):
        llama.reset()
        seconds, _ = timed(lambda: llama.create_completion(prompt, max_tokens=1, temperature=0.0))
        rates.append(len(prompt) / seconds)
    print(f"\nprompt evaluation   {statistics.median(rates):8.1f} tokens/s  ({len(prompt)} tokens, cold cache)")

    # Generation throughput: up to 128 tokens of an essay after a short prompt, minus its evaluation.
    short = loaded.tokens(loaded.template.render([Message(role="user", content="Write an essay about PID control.")]))
    llama.reset()
    eval_seconds, _ = timed(lambda: llama.create_completion(short, max_tokens=1, temperature=0.0))
    llama.reset()
    seconds, out = timed(lambda: llama.create_completion(short, max_tokens=128, temperature=0.0))
    generated = out["usage"]["completion_tokens"]
    print(f"generation          {(generated - 1) / (seconds - eval_seconds):8.1f} tokens/s  ({generated} tokens)")

    # KV cache: two calls sharing the system prefix, different questions.
    llama.reset()
    first = backend.chat([system, {"role": "user", "content": "Design a PI controller for 1/(s+1)."}], max_tokens=16)
    second = backend.chat([system, {"role": "user", "content": "Design a lead compensator for 1/s^2."}], max_tokens=16)
    print(f"\nshared prefix       {prefix_tokens} tokens")
    for label, result in (("first call", first), ("second call", second)):
        evaluated = result.prompt_tokens - result.cached_tokens
        print(
            f"{label:<19} {result.wall_s:8.3f} s  prompt {result.prompt_tokens}, "
            f"from cache {result.cached_tokens}, evaluated {evaluated}, generated {result.completion_tokens}"
        )
    print(f"second / first      {second.wall_s / first.wall_s:8.2f}")

    # Wrapper overhead: same prompt, grammar and sampling, bare call vs backend.chat().
    messages = [system, Message(role="user", content="Design a PI controller for 1/(s+1). Reply in JSON.")]
    tokens = loaded.tokens(loaded.template.render(messages))
    grammar_text = schema_to_gbnf(SCHEMA)

    def bare() -> str:
        grammar = llama_cpp.LlamaGrammar.from_string(grammar_text, verbose=False)
        out = llama.create_completion(tokens, max_tokens=64, temperature=0.0, seed=0, grammar=grammar, stop=loaded.stop)
        return out["choices"][0]["text"]

    def ours() -> str:
        return backend.chat(messages, schema=SCHEMA, temperature=0.0, seed=0, max_tokens=64).text

    answer = bare()
    work_s = min(
        timed(lambda: (validate(parse_answer(answer)[0], SCHEMA), loaded.tokens(loaded.template.render(messages))))[0]
        for _ in range(20)
    )
    print(f"\nwrapper work per call (render, tokenize, parse, validate): {work_s * 1000:.2f} ms")
    for state in ("cold", "warm"):
        bare_times: list[float] = []
        our_times: list[float] = []
        for _ in range(args.repeats):
            for call, times in ((bare, bare_times), (ours, our_times)):
                if state == "cold":
                    llama.reset()
                else:
                    call()
                seconds, _ = timed(call)
                times.append(seconds)
            if bare() != ours():
                raise SystemExit("bare and wrapped calls gave different answers; the comparison is void")
        bare_s, our_s = statistics.median(bare_times), statistics.median(our_times)
        print(
            f"\nwrapper, {state} cache   bare {bare_s * 1000:8.1f} ms   ours {our_s * 1000:8.1f} ms   "
            f"overhead {(our_s - bare_s) * 1000:+6.1f} ms ({(our_s / bare_s - 1) * 100:+.1f}%)"
        )


if __name__ == "__main__":
    main()
