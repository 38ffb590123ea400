"""The fine-tuning kit removes or replaces only folders it wrote, and checks init_adapter first.

Real folders and files throughout: a user's ``.cache.old/``, ``x.tmp/`` or a file inside
``checkpoint-last/`` survives every cleanup; a folder in a save's way that the kit did not
write is refused with one line. A recipe's ``init_adapter`` is read from the recipe's
folder and refused (missing, a folder, not GGUF, a full model, another rank) before any
data or model loads.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from llm_fixtures import write_gguf, write_lora
from typer.testing import CliRunner

from controlagent.cli.app import app
from controlagent.finetune import checkpoints as C

runner = CliRunner()


def checkpoint(folder: Path, extra: dict[str, str] | None = None) -> Path:
    """A folder holding what a save writes (contents are placeholders), plus ``extra`` files."""
    folder.mkdir(parents=True)
    for name in C.FILES:
        (folder / name).write_text("{}" if name.endswith(".json") else "x")
    for name, text in (extra or {}).items():
        (folder / name).write_text(text)
    return folder


def user_files(out: Path) -> dict[Path, str]:
    """A user's files inside a training out folder, under names the kit once cleaned up."""
    files = {out / ".cache.old" / "data.txt": "mine", out / ".notes.tmp" / "n.txt": "mine too",
             out / "checkpoint-last" / "user.txt": "keep me", out / ".final.tmp" / "x": "and me"}
    for path, text in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return files


def test_cleanup_removes_only_the_kits_marked_folders(tmp_path: Path) -> None:
    files = user_files(tmp_path)
    stale = checkpoint(tmp_path / f".final.abc{C.TMP_SUFFIX}", {C.MARKER: ""})
    unmarked = checkpoint(tmp_path / f".final.def{C.TMP_SUFFIX}")  # the suffix alone is not enough
    tampered = checkpoint(tmp_path / f".final.ghi{C.OLD_SUFFIX}", {C.MARKER: "", "mine.txt": "user"})
    C.clean_stale(tmp_path)
    C.remove_owned(tmp_path / "checkpoint-last")
    assert not stale.exists() and unmarked.exists() and (tampered / "mine.txt").read_text() == "user"
    assert {p: p.read_text() for p in files} == files


def test_a_folder_in_a_saves_way_that_the_kit_did_not_write_is_refused(tmp_path: Path) -> None:
    user_files(tmp_path)
    checkpoint(tmp_path / "final", {"notes.md": "results"})
    (tmp_path / "checkpoint-4").write_text("a file, not a folder")
    checkpoint(tmp_path / "checkpoint-2")
    C.check_targets([tmp_path / "checkpoint-2", tmp_path / "missing"])  # the kit's own, or nothing: fine
    for name, why in (("checkpoint-last", "user.txt"), ("final", "notes.md"), ("checkpoint-4", "is not a folder")):
        with pytest.raises(C.CheckpointError, match=why):
            C.check_targets([tmp_path / name])
    link = tmp_path / "checkpoint-6"
    link.symlink_to(tmp_path / "checkpoint-2")
    assert not C.owned(link)


def test_save_checkpoint_replaces_only_its_own_folder(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    import torch

    class Model:  # what save_checkpoint asks of a peft model: save_pretrained
        def save_pretrained(self, where: str) -> None:
            (Path(where) / "adapter_model.safetensors").write_bytes(b"weights")
            (Path(where) / "adapter_config.json").write_text("{}")

    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
    where = tmp_path / "final"
    for step in (1, 2):
        C.save_checkpoint(Model(), optimizer, where, {"step": step})
    assert json.loads((where / C.META).read_text())["step"] == 2 and C.owned(where)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["final"]  # no temporary folder left
    (where / "notes.txt").write_text("a user's note")
    with pytest.raises(C.CheckpointError, match="notes.txt"):
        C.save_checkpoint(Model(), optimizer, where, {"step": 3})
    assert (where / "notes.txt").read_text() == "a user's note" and json.loads((where / C.META).read_text())["step"] == 2


# ----------------------------------------------------------------------------- init_adapter

def recipe_file(folder: Path, init_adapter: str, r: int = 4, alpha: float = 4.0,
                targets: str = '["q_proj"]') -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "recipe.toml"
    path.write_text(f'base = "smollm2-135m-instruct"\ndataset = "data"\nout = "out"\ninit_adapter = "{init_adapter}"\n'
                    f"[lora]\nr = {r}\nalpha = {alpha}\ntarget_modules = {targets}\n")
    return path


def test_a_relative_init_adapter_is_read_from_the_recipes_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from controlagent.finetune.train import Recipe, init_file

    (tmp_path / "recipes" / "adapters").mkdir(parents=True)
    lora = write_lora(tmp_path / "recipes" / "adapters" / "a.gguf", strength=0.0)
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    for value in ("adapters/a.gguf", "./adapters/a.gguf"):
        recipe = Recipe.load(recipe_file(tmp_path / "recipes", value))
        assert Path(recipe.init_adapter) == lora.resolve() and init_file(recipe) == lora.resolve()
    every = '["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]'
    named = Recipe.load(recipe_file(tmp_path / "recipes", "controlagent-paper-smollm2-135m-v4", r=16, alpha=32.0,
                                    targets=every))
    assert named.init_adapter == "controlagent-paper-smollm2-135m-v4" and init_file(named).suffix == ".gguf"


@pytest.mark.parametrize("make, why", [
    (lambda d: d / "missing.gguf", "no such file"),
    (lambda d: (d / "folder.gguf").mkdir() or d / "folder.gguf", "is a folder"),
    (lambda d: (d / "text.gguf").write_text("not gguf") and d / "text.gguf", "not a GGUF file"),
    (lambda d: write_gguf(d / "model.gguf"), "not a GGUF LoRA adapter"),
    (lambda d: write_lora(d / "r2.gguf", strength=0.1, rank=2), r"r=\[2\]"),
    (lambda d: write_lora(d / "q.gguf", strength=0.1), "target_modules"),
])
def test_a_bad_init_adapter_fails_before_any_data_or_model_loads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 make, why: str) -> None:
    from controlagent.finetune import train as T

    adapter = make(tmp_path)
    targets = '["q_proj", "v_proj"]' if why == "target_modules" else '["q_proj"]'
    config = recipe_file(tmp_path / "r", str(adapter), targets=targets)

    def never(*args: object) -> None:
        raise AssertionError("the base model or the data was loaded")

    monkeypatch.setattr(T, "load_base", never)
    monkeypatch.setattr(T, "_encode_dataset", never)
    result = runner.invoke(app, ["finetune", "train", "--config", str(config)])
    assert result.exit_code == 2 and "Traceback" not in result.output, result.output
    assert result.output.count("\n") == 1 and result.output.startswith("error: init_adapter"), result.output
    assert re.search(why, result.output), result.output


def test_a_dangling_link_or_a_file_as_out_gets_a_sentence_not_file_exists(tmp_path: Path) -> None:
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "a-file").write_text("x")
    for out, why in (("dangling", "is a symbolic link to .*nowhere, which does not exist"),
                     ("a-file/sub", "a-file exists and is not a folder")):
        config = tmp_path / "recipe.toml"
        config.write_text(f'base = "smollm2-135m-instruct"\ndataset = "data"\nout = "{out}"\n')
        result = runner.invoke(app, ["finetune", "train", "--config", str(config)])
        assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
        assert re.search(why, result.output) and "File exists" not in result.output, result.output
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("meta", ["{not json", "[]", '{"step": 2}'])
def test_export_of_a_checkpoint_with_a_broken_record_is_one_line(tmp_path: Path, meta: str) -> None:
    folder = checkpoint(tmp_path / "ck")
    (folder / C.META).write_text(meta)
    (folder / "adapter_config.json").write_text('{"lora_alpha": 4}')
    result = runner.invoke(app, ["finetune", "export", str(folder), "--out", str(tmp_path / "a.gguf")])
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert "controlagent.json" in result.output and "internal error" not in result.output, result.output
    assert not (tmp_path / "a.gguf").exists()


def test_a_resumed_run_removes_only_the_partial_traces_a_solver_writes(tmp_path: Path) -> None:
    command = ["eval", "run", "--method", "expert", "--types", "first_order_stable_fast", "--limit", "1",
               "--out", str(tmp_path / "run"), "--quiet"]
    assert runner.invoke(app, command).exit_code == 0
    traces = tmp_path / "run" / "traces"
    mine, killed = traces / "notes.part", traces / "first_order_stable_fast_1_0.jsonl.4242.part"
    mine.write_text("a user's file")
    killed.write_text('{"trace_version": 1, "kind": "task"}\n')
    assert runner.invoke(app, command).exit_code == 0
    assert mine.read_text() == "a user's file" and not killed.exists()


@pytest.mark.parametrize("command", [["eval", "run", "--method", "expert", "--types", "first_order_stable_fast",
                                      "--limit", "1", "--quiet", "--out"],
                                     ["design", "1/(s+1)", "--pm", "45", "--ts", "0.1:10", "--backend", "expert",
                                      "--out"]])
def test_every_output_folder_names_a_dangling_link(tmp_path: Path, command: list[str]) -> None:
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    for out in (tmp_path / "dangling", tmp_path / "dangling" / "sub"):
        result = runner.invoke(app, [*command, str(out)])
        assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
        assert "which does not exist" in result.output and "File exists" not in result.output, result.output
    assert not (tmp_path / "nowhere").exists()
