"""Fine-tuning: teacher traces → SFT dataset → LoRA steps → GGUF adapter → llama.cpp."""


from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
from llm_fixtures import GEMMA, SMOLLM2, needs_gemma, needs_llama_cpp

from controlagent.finetune.data import Example, FinetuneError, dedupe, run_teacher, split_by_task


def _ex(task: str, i: int, answer: str = "a") -> Example:
    return Example([{"role": "user", "content": f"{task}-{i}"}], answer, task, 1, i, "x")


def test_split_is_by_task_and_seeded() -> None:
    examples = [_ex(f"t{t}", i) for t in range(10) for i in range(3)]
    train, val = split_by_task(examples, 0.3, seed=7)
    assert {e.task for e in train}.isdisjoint({e.task for e in val})
    assert len({e.task for e in val}) == 3 and len(train) + len(val) == 30
    again = split_by_task(examples, 0.3, seed=7)
    assert [e.task for e in again[1]] == [e.task for e in val]
    assert split_by_task(examples[:3] + examples[3:6], 0.1, seed=0)[1]  # two tasks: one held out


def test_dedupe_keeps_first_identical_pair() -> None:
    a, b = _ex("t", 1), _ex("u", 1)
    same_as_a = Example(a.messages, a.answer, "other", 2, 5, "y")
    other_answer = Example(a.messages, "different", "t", 1, 1, "x")
    assert dedupe([a, same_as_a, b, other_answer]) == [a, b, other_answer]


def test_teacher_refuses_the_evaluation_seed(tmp_path: Path) -> None:
    with pytest.raises(FinetuneError, match="evaluation"):
        run_teacher([0], tmp_path)


def _first_iterations(run_dir: Path) -> dict[tuple[str, int], dict]:
    out = {}
    for f in (run_dir / "traces").glob("*.jsonl"):
        records = [json.loads(line) for line in f.read_text().splitlines()]
        task = next(r for r in records if r["kind"] == "task")
        out[(task["type"], task["id"])] = next(r for r in records if r["kind"] == "iteration")
    return out


def test_teacher_perturbed_pass_reruns_exactly_the_perturbed_share(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from controlagent.cli.app import app

    types = "first_order_stable_fast,second_order_unstable"
    res = CliRunner().invoke(app, ["finetune", "teacher", "--seeds", "1237", "--out", str(tmp_path), "--types", types,
                                   "--limit", "5", "--perturb", "0.4", "--quiet"])
    assert res.exit_code == 0, res.output
    assert res.stderr == ""  # --quiet: no progress bars
    clean, perturbed = tmp_path / "seed-1237", tmp_path / "seed-1237-perturbed"
    assert res.stdout.split() == [str(clean), str(perturbed)]
    first_clean, first_perturbed = _first_iterations(clean), _first_iterations(perturbed)
    assert len(first_clean) == 10 and all(r.get("teach") is not False for r in first_clean.values())
    # 40% of the 5 tasks of each type, only those, each one's first answer the deliberate bad start
    assert sorted(t for t, _ in first_perturbed) == ["first_order_stable_fast"] * 2 + ["second_order_unstable"] * 2
    assert set(first_perturbed) <= set(first_clean)
    assert all(r["teach"] is False for r in first_perturbed.values())
    assert all(first_perturbed[k]["parsed"]["parameter"][0] != first_clean[k]["parsed"]["parameter"][0]
               for k in first_perturbed)
    res = CliRunner().invoke(app, ["finetune", "teacher", "--seeds", "1237", "--out", str(tmp_path), "--types", types,
                                   "--limit", "5", "--quiet"])  # the same command resumes: nothing to redo
    assert res.exit_code == 0, res.output
    assert len((perturbed / "results.jsonl").read_text().splitlines()) == 4


def test_perturbed_share_is_exact_and_seeded() -> None:
    from controleval.generate import generate
    from controlagent.finetune.data import perturbed_tasks

    tasks = generate(1238, 50)["first_order_unstable"]
    chosen = perturbed_tasks(tasks, 0.4, 1238)
    assert len(chosen) == 20 and chosen == perturbed_tasks(tasks, 0.4, 1238)
    assert chosen != perturbed_tasks(tasks, 0.4, 1239) and perturbed_tasks(tasks, 0.0, 1) == []
    with pytest.raises(FinetuneError, match="--perturb"):
        perturbed_tasks(tasks, 1.5, 1)


def measured(plant: dict, knobs: list[float]) -> dict | None:
    """The controller the loop measured for ``knobs`` on ``plant`` (as a trace records it)."""
    from controlagent.control.loopshape import loop_shaping
    from controlagent.control.plant import Plant

    return loop_shaping(Plant.from_coeffs(plant["num"], plant["den"], plant.get("delay", 0.0)), *knobs).to_dict()


def test_an_answer_with_a_wrong_written_step_is_not_a_target(tmp_path: Path) -> None:
    from controlagent.finetune.data import trajectory_from_trace
    from controlagent.outputs.trace_file import TraceWriter

    chat = [{"role": "user", "content": "Plant: G(s) = 5/(s + 2)\nTried: #1 [0.45, 3]"}]
    plant = {"num": [5.0], "den": [1.0, 2.0], "delay": 0.0}
    with TraceWriter(tmp_path / "t.jsonl") as tw:
        tw.write("task", task="t", type="x", id=0, plant=plant,
                 requirements={"phase_margin_min": 60, "settling_time_min": 0.1, "settling_time_max": 5.0,
                               "steadystate_error_max": 1e-4})
        for k, design in enumerate(["slow: 2*0.4 = 0.9", "slow: 2*0.45 = 0.9"], 1):
            answer = {"design": design, "parameter": [0.9, 3.0]}
            tw.write("iteration", task="t", agent=1, iteration=k, messages=chat, raw_answer=json.dumps(answer),
                     parsed=answer, parameter=answer["parameter"], controller=measured(plant, [0.9, 3.0]))
        tw.write("final", task="t", success=True)
    t = trajectory_from_trace(tmp_path / "t.jsonl")
    assert t is not None and t.iterations == 2
    assert [json.loads(e.answer)["design"] for e in t.examples] == ["slow: 2*0.45 = 0.9"]


def test_a_false_bracket_a_wrong_way_or_an_unmeasured_answer_is_not_a_target(tmp_path: Path) -> None:
    from controlagent.finetune.data import trajectory_from_trace
    from controlagent.outputs.trace_file import TraceWriter

    chat = [{"role": "user", "content": "Plant: G(s) = 19.95/(s + 0.3897)\nTried: #1 [0.5, 3] #2 [1, 3] #3 [1.5, 3] "
                                        "#4 [0.75, 3]"}]
    steps = [("start", [0.5, 3.0], {"stable": True, "settling_time": 27.0}, None),  # slow
             ("slow: 2*0.5 = 1", [1.0, 3.0], {"stable": True, "settling_time": 6.4}, None),  # slow again
             ("between 0.5 and 1: 0.5+1 = 1.5; /2 = 0.75", [0.75, 3.0], {"stable": True, "settling_time": 12.0}, None),
             ("slow: 2*1 = 2; beta_b 2*3 = 600", [2.0, 600.0], None, "beta_b = 600 is above its bound <= 100"),
             ("fast: 0.75/2 = 0.375", [0.375, 3.0], {"stable": True, "settling_time": 30.0}, None),  # down from slow
             ("slow: 2*1.5 = 3", [3.0, 3.0], {"stable": True, "settling_time": 3.0}, None)]
    with TraceWriter(tmp_path / "t.jsonl") as tw:
        tw.write("task", task="t", type="x", id=0, plant={"num": [19.95], "den": [1, 0.3897], "delay": 0.0},
                 requirements={"phase_margin_min": 71.54, "settling_time_min": 0.005, "settling_time_max": 3.726,
                               "steadystate_error_max": 1e-4})
        for k, (design, knobs, metrics, error) in enumerate(steps, 1):
            answer = {"design": design, "parameter": knobs}
            tw.write("iteration", task="t", agent=1, iteration=k, messages=chat, raw_answer=json.dumps(answer),
                     parsed=answer, parameter=knobs, metrics=metrics, error=error,
                     controller=None if error else measured({"num": [19.95], "den": [1, 0.3897]}, knobs))
        tw.write("final", task="t", success=True)
    t = trajectory_from_trace(tmp_path / "t.jsonl")
    assert t is not None and t.iterations == 6
    assert [json.loads(e.answer)["design"] for e in t.examples] == ["start", "slow: 2*0.5 = 1", "slow: 2*1.5 = 3"]


def test_steps_that_do_not_give_the_knobs_or_use_numbers_from_nowhere_are_not_targets(tmp_path: Path) -> None:
    from controlagent.finetune.data import trajectory_from_trace
    from controlagent.outputs.trace_file import TraceWriter

    chat = [{"role": "user", "content": "Need: stable, PM >= 60 deg, Ts in [0.0002, 0.08994] s\nTried: #1 [120, 3] #2 [240, 30]"}]
    steps = [("start: 12/0.1 = 120; beta_b 3", [120.0, 3.0], 0.2),  # 0.08994 is 0.09 to one digit, never 0.1
             ("slow: 2*120 = 240", [240.0, 30.0], 0.15),  # the steps keep beta_b at 3
             ("slow: 2*240 = 480", [480.0, 30.0], 0.05),  # measured from the design before: consistent
             ("Raising the crossover again, to 300", [300.0, 3.0], 0.07)]  # prose: not judged by the steps
    with TraceWriter(tmp_path / "t.jsonl") as tw:
        tw.write("task", task="t", type="x", id=0, plant={"num": [0.6], "den": [1, -15], "delay": 0.0},
                 requirements={"phase_margin_min": 60, "settling_time_min": 0.0002, "settling_time_max": 0.08994,
                               "steadystate_error_max": 1e-4})
        for k, (design, knobs, ts) in enumerate(steps, 1):
            answer = {"design": design, "parameter": knobs}
            tw.write("iteration", task="t", agent=2, iteration=k, messages=chat, raw_answer=json.dumps(answer),
                     parsed=answer, parameter=knobs, metrics={"stable": True, "settling_time": ts}, error=None,
                     controller=measured({"num": [0.6], "den": [1, -15]}, knobs))
        tw.write("final", task="t", success=True)
    t = trajectory_from_trace(tmp_path / "t.jsonl")
    assert [json.loads(e.answer)["parameter"] for e in t.examples] == [[480.0, 30.0], [300.0, 3.0]]


def test_teacher_traces_become_a_dataset(tmp_path: Path) -> None:
    pytest.importorskip("datasets")
    from controlagent.finetune.data import build_dataset

    (run_dir,) = run_teacher([1234], tmp_path / "teacher", limit=2, perturb=0, progress=False)
    assert (run_dir / "results.jsonl").is_file() and list((run_dir / "traces").glob("*.jsonl"))
    first = json.loads(next((run_dir / "traces").glob("*.jsonl")).read_text().splitlines()[1])
    assert first["messages"][0]["content"].startswith("Tune") or len(first["messages"][0]["content"]) < 2000
    stats = build_dataset([run_dir, run_dir], tmp_path / "data", validation=0.25, seed=3)
    assert stats["examples_before_dedup"] == 2 * stats["all"]["examples"]  # the same run twice dedups
    assert stats["train"]["tasks"] + stats["validation"]["tasks"] == stats["all"]["tasks"]
    import datasets

    dd = datasets.load_from_disk(str(tmp_path / "data"))
    row = dd["train"][0]
    assert row["messages"][-1]["role"] == "assistant" and json.loads(row["messages"][-1]["content"])["parameter"]


@pytest.mark.llm
def test_training_prompt_is_the_inference_prompt(tmp_path: Path) -> None:
    needs_llama_cpp()
    from controlagent.finetune.prompt import PromptRenderer
    from controlagent.llm.llamacpp import LlamaCppBackend

    (run_dir,) = run_teacher([1235], tmp_path, limit=1, perturb=0, progress=False)
    chats = [json.loads(line)["messages"] for f in sorted((run_dir / "traces").glob("*.jsonl"))
             for line in f.read_text().splitlines() if json.loads(line)["kind"] == "iteration"]
    renderer = PromptRenderer(SMOLLM2)
    backend = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter="none")
    for chat in chats[:4]:
        prompt = renderer.render(chat)
        assert prompt == backend.render_prompt(chat)
        assert renderer.prompt_tokens(prompt) == backend._loaded().tokens(prompt)
    encoded = renderer.encode([*chats[0], {"role": "assistant", "content": '{"design": "d", "parameter": [1]}'}], 2048)
    n_prompt = len(renderer.prompt_tokens(renderer.render(chats[0])))
    assert encoded["labels"][:n_prompt] == [-100] * n_prompt and encoded["labels"][-1] == renderer.eos_id


def test_permute_rows_matches_llama_convention() -> None:
    np = pytest.importorskip("numpy")
    from controlagent.finetune.export import permute_rows

    w = np.arange(8 * 3).reshape(8, 3)  # 2 heads of 4 rows: halves interleaved per head
    p = permute_rows(w, 2)
    assert [int(r[0]) // 3 for r in p] == [0, 2, 1, 3, 4, 6, 5, 7]


def _overlap(a: str, b: str) -> float:
    """Fraction of b's characters matched by a's common prefix with b."""
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n / max(1, len(b))


@pytest.mark.slow  # ~90 s (SmolLM2) and ~3 min (Gemma) on 2 cores: model load from GGUF + 24 LoRA steps
@pytest.mark.llm
@pytest.mark.parametrize("base", [SMOLLM2, pytest.param(GEMMA, marks=needs_gemma)])
def test_lora_round_trip_moves_the_answer_toward_the_target(isolated_home: Path, base: str) -> None:
    """Train, export and load in llama.cpp: the exported tensors must be the ones peft trained
    (names, and the Q/K row order, which differs between the llama and gemma3 conversions)."""
    needs_llama_cpp()
    for module in ("torch", "transformers", "peft", "datasets", "gguf"):
        pytest.importorskip(module)
    from controlagent.finetune.data import build_dataset
    from controlagent.finetune.export import export, register
    from controlagent.finetune.train import Recipe, train
    from controlagent.llm.llamacpp import LlamaCppBackend

    tmp = isolated_home
    (run_dir,) = run_teacher([1236], tmp / "teacher", types=["first_order_stable_fast"], limit=1, perturb=0, progress=False)
    build_dataset([run_dir], tmp / "data", validation=0.0)
    recipe = Recipe(base=base, dataset=str(tmp / "data"), out=str(tmp / "run"), r=4, alpha=8.0, dropout=0.0,
                    target_modules=["q_proj", "k_proj", "v_proj", "o_proj"], lr=3e-3, batch_size=1, max_steps=24,
                    max_len=768, seed=0, checkpoint_every=12, limit=1)
    final = train(recipe, progress=False)
    meta = json.loads((final / "controlagent.json").read_text())
    assert meta["losses"][-1] < meta["losses"][0] / 4
    assert (tmp / "run" / "checkpoint-12" / "adapter_model.safetensors").is_file()
    adapter = export(final, tmp / "adapter.gguf")
    register("trained-lora", adapter, final)
    assert json.loads(adapter.with_suffix(".provenance.json").read_text())["base"] == base

    import datasets

    row = datasets.load_from_disk(str(tmp / "data"))["train"][0]
    prompt, target = row["messages"][:-1], row["messages"][-1]["content"]
    n = len(target) // 6 + 40
    bare = LlamaCppBackend(base, n_ctx=2048, adapter="none").chat(prompt, temperature=0.0, max_tokens=n).text
    tuned = LlamaCppBackend(base, n_ctx=2048, adapter="trained-lora").chat(prompt, temperature=0.0, max_tokens=n).text
    assert _overlap(tuned, target) > 0.5, (tuned, target)
    assert _overlap(bare, target) < 0.1, (bare, target)
    check_init_adapter_round_trip(recipe, final, adapter)


def check_init_adapter_round_trip(recipe: object, final: Path, adapter: Path) -> None:
    """A recipe's ``init_adapter`` loads an exported GGUF back into peft: exporting the loaded
    weights again gives the same tensors (names, Q/K row order, values to f16)."""
    import dataclasses
    import shutil

    import numpy as np
    from peft import LoraConfig, get_peft_model

    from controlagent.finetune.export import lora_tensors
    from controlagent.finetune.train import initialise, load_base

    again = dataclasses.replace(recipe, init_adapter=str(adapter))
    model, _ = load_base(again.base)
    model = get_peft_model(model, LoraConfig(r=again.r, lora_alpha=again.alpha, lora_dropout=0.0, bias="none",
                                             target_modules=list(again.target_modules), task_type="CAUSAL_LM"))
    initialise(model, again)
    copy = final.parent / "reloaded"
    model.save_pretrained(str(copy))
    shutil.copy(final / "controlagent.json", copy / "controlagent.json")
    first, second = lora_tensors(final)[0], lora_tensors(copy)[0]
    assert sorted(first) == sorted(second)
    for name, value in first.items():
        assert np.array_equal(value.astype(np.float16), second[name].astype(np.float16)), name
    with pytest.raises(FinetuneError, match="the recipe says r=8"):
        initialise(model, dataclasses.replace(again, r=8))
    from controlagent.catalog.file_checks import sha256_file
    from controlagent.finetune.train import train

    more = train(dataclasses.replace(again, out=str(final.parent / "again"), max_steps=1), progress=False)
    meta, before = (json.loads((d / "controlagent.json").read_text()) for d in (more, final))
    assert meta["init_adapter"] == {"adapter": str(adapter), "sha256": sha256_file(adapter)}
    assert meta["losses"][0] < before["losses"][0] / 4  # it starts from the trained weights, not zeros


@pytest.mark.llm
def test_finetune_eval_compares_base_and_adapter_on_the_same_tasks(tmp_path: Path) -> None:
    needs_llama_cpp()
    from typer.testing import CliRunner

    from controlagent.cli.app import app

    out = tmp_path / "cmp"
    args = ["finetune", "eval", "--out", str(out), "--types", "first_order_stable_fast,second_order_unstable",
            "--limit", "1", "--max-iter", "2", "--reference", "expert", "--quiet"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    manifests = {n: json.loads((out / n / "manifest.json").read_text()) for n in ("base", "adapter", "expert")}
    assert manifests["base"]["adapter"] is None
    assert manifests["adapter"]["adapter"] == "controlagent-smollm2-135m"
    assert manifests["base"]["options"] == manifests["adapter"]["options"]  # identical prompts and budget
    keys = [sorted((json.loads(x)["type"], json.loads(x)["id"]) for x in (out / n / "results.jsonl").read_text().splitlines())
            for n in manifests]
    assert keys[0] == keys[1] == keys[2] and len(keys[0]) == 2
    table = (out / "compare.md").read_text()
    assert "| 1st stb fast |" in table and "| overall |" in table
    assert "paper: ControlAgent" not in table and "(ControlAgent) are left out" in table  # assisted runs only
    assert res.stdout.strip().endswith(table.strip().splitlines()[-1])


def test_data_refuses_traces_of_evaluation_tasks_by_content(tmp_path: Path) -> None:
    """Traces of builtin evaluation tasks are refused with one line, also under another name."""
    pytest.importorskip("datasets")
    from typer.testing import CliRunner

    from controlagent.cli.app import app
    from controleval.runner import load_task_set
    from controleval.tasks import save_tasks

    runner = CliRunner()
    for source in ("builtin", "engineering", "tuning"):
        run = tmp_path / f"eval-{source}"
        res = runner.invoke(app, ["eval", "run", "--tasks", source, "--method", "stepwise", "--limit", "1",
                                  "--out", str(run), "--quiet"])
        assert res.exit_code == 0, res.output
        res = runner.invoke(app, ["finetune", "data", str(run), "--out", str(tmp_path / f"data-{source}")])
        assert res.exit_code == 2, res.output
        assert res.output.count("\n") == 1 and "evaluation task" in res.output, res.output
    # the same plant and requirements copied into a file of another name and type are still refused
    task = load_task_set("builtin").tasks["first_order_unstable"][3]
    renamed = tmp_path / "renamed"
    from dataclasses import replace

    save_tasks({"first_order_stable_fast": [replace(task, type="first_order_stable_fast", id=77)]}, renamed)
    run = tmp_path / "eval-renamed"
    assert runner.invoke(app, ["eval", "run", "--tasks", str(renamed), "--method", "stepwise", "--out", str(run),
                               "--quiet"]).exit_code == 0
    res = runner.invoke(app, ["finetune", "data", str(run), "--out", str(tmp_path / "data-renamed")])
    assert res.exit_code == 2 and "first_order_unstable/3" in res.output, res.output


def test_data_keeps_verified_and_shortest_trajectories(tmp_path: Path) -> None:
    pytest.importorskip("datasets")
    from controlagent.finetune.data import build_dataset, trajectory_from_trace

    (run_dir,) = run_teacher([1237], tmp_path / "teacher", types=["first_order_stable_slow"], limit=3, perturb=0,
                             progress=False, protocol="paper")
    traces = sorted((run_dir / "traces").glob("*.jsonl"))
    assert all(trajectory_from_trace(p).verified for p in traces)
    # a copy of the first task's trace with a longer path to the same success: not kept
    longer = tmp_path / "longer" / "traces"
    longer.mkdir(parents=True)
    records = [json.loads(x) for x in traces[0].read_text().splitlines()]
    first_iteration = next(r for r in records if r["kind"] == "iteration")
    padded = [records[0]] + [dict(first_iteration, raw_answer=first_iteration["raw_answer"] + " ")] * 3 + records[1:]
    (longer / "a.jsonl").write_text("".join(json.dumps(r) + "\n" for r in padded))
    # a trace claiming success whose controller does not meet the requirements: not verified
    forged = tmp_path / "forged" / "traces"
    forged.mkdir(parents=True)
    final = dict(records[-1], success=True, controller={"num": [1e-3], "den": [1.0, 0.0]})
    (forged / "b.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [*records[:-1], final]))
    assert not trajectory_from_trace(forged / "b.jsonl").verified
    one = build_dataset([run_dir], tmp_path / "d1", validation=0.0)
    both = build_dataset([run_dir, tmp_path / "longer", tmp_path / "forged"], tmp_path / "d2", validation=0.0)
    assert both["all"]["examples"] == one["all"]["examples"]
    assert both["trajectories"] == {"finished": len(traces) + 2, "verified": len(traces) + 1, "kept": len(traces)}
    every = build_dataset([run_dir, tmp_path / "longer"], tmp_path / "d3", validation=0.0, keep="all")
    assert every["all"]["examples"] > one["all"]["examples"]


@pytest.mark.slow  # ~2 min on 2 cores: a server, two tasks over HTTP, model load from GGUF, 4 LoRA steps
@pytest.mark.llm
def test_distillation_from_an_endpoint_to_a_local_adapter(isolated_home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The documented recipe end to end: a stronger model behind an OpenAI-compatible server
    (here a real local llama.cpp server with the paper specialist standing in for it) →
    `finetune collect` traces → `finetune data` (verified only) → `train` → `export` → a
    GGUF adapter that llama.cpp loads."""
    needs_llama_cpp()
    for module in ("torch", "transformers", "peft", "datasets", "gguf"):
        pytest.importorskip(module)
    import secrets
    import subprocess
    import sys
    import time

    from llm_fixtures import free_port, stop, wait_ready
    from typer.testing import CliRunner

    from controlagent.cli.app import app
    from controlagent.finetune.train import Recipe, train
    from controlagent.llm.llamacpp import LlamaCppBackend

    tmp = isolated_home
    port, secret = free_port(), "sk-test-" + secrets.token_hex(8)
    log = tmp / "server.log"
    with log.open("wb") as out:
        server = subprocess.Popen([sys.executable, "-m", "controlagent.llm.serve", "--model", SMOLLM2, "--lora_path",
                                   "controlagent-paper-smollm2-135m", "--host", "127.0.0.1", "--port", str(port),
                                   "--n_ctx", "2048", "--verbose", "False"], stdout=out, stderr=subprocess.STDOUT,
                                  env={**__import__("os").environ, "API_KEY": secret})
    base_url = f"http://127.0.0.1:{port}/v1"
    try:
        wait_ready(server, base_url, secret, log, deadline=time.monotonic() + 90)
        monkeypatch.setenv("TEACHER_KEY", secret)
        runner = CliRunner()
        res = runner.invoke(app, ["finetune", "collect", "--seeds", "1240", "--out", str(tmp / "collect"),
                                  "--protocol", "paper", "--backend", "openai", "--base-url", base_url, "--model",
                                  "teacher", "--api-key-env", "TEACHER_KEY", "--compact", "--temperature", "0.2",
                                  "--types", "first_order_stable_moderate", "--limit", "2", "--quiet"])
        assert res.exit_code == 0, res.output
    finally:
        stop(server)
    run_dir = tmp / "collect" / "seed-1240"
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["backend"] == "openai" and manifest["protocol"] == "paper" and secret not in json.dumps(manifest)
    assert all(secret not in p.read_text() for p in (run_dir / "traces").glob("*.jsonl"))
    res = CliRunner().invoke(app, ["finetune", "data", str(run_dir), "--out", str(tmp / "data"), "--validation", "0"])
    assert res.exit_code == 0, res.output
    stats = json.loads((tmp / "data" / "stats.json").read_text())
    assert stats["trajectories"]["verified"] >= 1 and stats["protocols"] == ["paper"]
    recipe = Recipe(base=SMOLLM2, dataset=str(tmp / "data"), out=str(tmp / "run"), r=4, alpha=8.0, dropout=0.0,
                    target_modules=["q_proj", "v_proj"], lr=1e-3, batch_size=1, max_steps=4, max_len=768, seed=0,
                    checkpoint_every=4, limit=2)
    final = train(recipe, progress=False)
    res = CliRunner().invoke(app, ["finetune", "export", str(final), "--out", str(tmp / "student.gguf"),
                                   "--register", "student"])
    assert res.exit_code == 0, res.output
    reply = LlamaCppBackend(SMOLLM2, n_ctx=2048, adapter="student").chat(
        [{"role": "user", "content": "hi"}], temperature=0.0, max_tokens=4)
    assert reply.error is None or reply.text


def test_balancing_caps_each_kind_of_move_and_keeps_the_rare_ones() -> None:
    from controlagent.finetune.data import Example, balance_moves
    from controlagent.finetune.moves import move_kind

    def ex(design: str, i: int) -> Example:
        return Example([{"role": "user", "content": f"task {i}"}], json.dumps({"design": design, "parameter": [1, 3]}),
                       f"t{i}", 1, 1, "x")

    common = [ex(f"slow: 2*{i} = {2 * i}", i) for i in range(1, 40)]
    rare = [ex("unstable twice: pure integral, beta_b 0, beta_l 1", 100), ex("PM short: 2*240 = 480", 101)]
    kept = balance_moves(common[:20] + rare + common[20:], 5, seed=0)
    kinds = [move_kind(e.answer) for e in kept]
    assert kinds.count("slow up") == 5 and "unstable twice pure integral" in kinds and "PM short omega_L up" in kinds
    assert kept == [e for e in common[:20] + rare + common[20:] if e in kept]  # the order is kept
    assert balance_moves(common, 5, seed=0) == balance_moves(common, 5, seed=0)  # seeded
    assert move_kind("not json") == "other" and move_kind('{"design": "I raise the crossover"}') == "other"
    with pytest.raises(Exception, match="at least 1"):
        balance_moves(common, 0, seed=0)


def test_floor_repeats_a_rare_move_but_never_more_than_max_repeat_times() -> None:
    from controlagent.finetune.data import MAX_REPEAT, Example, balance_moves
    from controlagent.finetune.moves import move_kind

    def ex(design: str, i: int) -> Example:
        return Example([{"role": "user", "content": f"task {i}"}], json.dumps({"design": design, "parameter": [1, 3]}),
                       f"t{i}", 1, 1, "x")

    common = [ex(f"slow: 2*{i} = {2 * i}", i) for i in range(1, 40)]
    halvings = [ex(f"unstable: {2 * i}/2 = {i}", 200 + i) for i in range(1, 4)]
    once = [ex("PM short: 2*240 = 480", 300)]
    got = balance_moves(common + halvings + once, 10, seed=1, floor=8)
    kinds = Counter(move_kind(e.answer) for e in got)
    assert kinds == {"slow up": 10, "unstable down": 8, "PM short omega_L up": MAX_REPEAT}
    per_halving = Counter(e.task for e in got if e in halvings)
    assert set(per_halving) == {h.task for h in halvings} and max(per_halving.values()) <= MAX_REPEAT
    assert max(per_halving.values()) - min(per_halving.values()) <= 1  # whole rounds before the draw
    no_cap = balance_moves(common + halvings, None, seed=1, floor=8)
    assert Counter(move_kind(e.answer) for e in no_cap) == {"slow up": 39, "unstable down": 8}
    with pytest.raises(Exception, match="--floor must be at least 1"):
        balance_moves(common, None, seed=0, floor=0)
