"""finetune train: validation loss, resume from the newest state, one history across segments, quiet libraries.

The training loop, checkpoints, resume and export run for real; only the base model is a
tiny random Llama with SmolLM2's vocabulary (loading the real 135M one takes a minute
here), while prompts are rendered and tokenized by llama.cpp from the real GGUF.
"""


from __future__ import annotations

import json
import logging
import os
import signal
import warnings
from pathlib import Path
from typing import Any

import pytest
from llm_fixtures import SMOLLM2, needs_llama_cpp
from typer.testing import CliRunner

from controlagent.cli.app import app

for _module in ("torch", "transformers", "peft", "datasets", "safetensors"):
    pytest.importorskip(_module)

from controlagent.finetune import train as T  # noqa: E402
from controlagent.finetune.data import build_dataset, run_teacher  # noqa: E402


def tiny_base(name: str) -> tuple[Any, Any]:
    """A 2-layer random Llama with the base's vocabulary, plus the real resolved base."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    from controlagent.catalog.models import resolve_model

    torch.manual_seed(0)
    config = LlamaConfig(vocab_size=49152, hidden_size=16, intermediate_size=32, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=2048)
    return LlamaForCausalLM(config), resolve_model(name)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    needs_llama_cpp()
    root = tmp_path_factory.mktemp("sft")
    (run_dir,) = run_teacher([1241], root / "teacher", types=["first_order_stable_fast", "second_order_unstable"],
                             limit=4, perturb=0, progress=False)
    build_dataset([run_dir], root / "data", validation=0.25, seed=1)
    return root / "data"


@pytest.fixture()
def tiny(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(T, "load_base", tiny_base)


def _recipe(dataset: Path, out: Path, **kw: Any) -> T.Recipe:
    base = dict(base=SMOLLM2, dataset=str(dataset), out=str(out), r=2, alpha=4.0, dropout=0.0, lr=1e-2,
                batch_size=2, max_steps=6, max_len=768, checkpoint_every=2, seed=0)
    return T.Recipe(**{**base, **kw})


def _meta(folder: Path) -> dict[str, Any]:
    return json.loads((folder / T.META).read_text())


class InterruptAt:
    """A progress stream that sends this process SIGINT once a given line is printed."""

    def __init__(self, marker: str) -> None:
        self.marker, self.text = marker, ""

    def write(self, text: str) -> int:
        self.text += text
        if self.marker in text:
            os.kill(os.getpid(), signal.SIGINT)
        return len(text)

    def flush(self) -> None:
        pass


def test_interrupted_run_resumes_from_its_last_step_with_one_history(dataset: Path, tmp_path: Path,
                                                                     tiny: None) -> None:
    whole = T.train(_recipe(dataset, tmp_path / "whole"), progress=False)
    stream = InterruptAt("step 3/6 loss")
    with pytest.raises(KeyboardInterrupt):
        T.train(_recipe(dataset, tmp_path / "cut"), progress=stream)
    assert "interrupted at step 3/6" in stream.text and "step 2/6 val_loss" in stream.text
    last = tmp_path / "cut" / T.LAST
    assert _meta(last)["step"] == 3 and len(_meta(last)["losses"]) == 3
    assert _meta(tmp_path / "cut" / "checkpoint-2")["step"] == 2
    assert T.latest_checkpoint(tmp_path / "cut") == last  # newer than the numbered checkpoint-2
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is restored

    log = InterruptAt("never")
    final = T.train(_recipe(dataset, tmp_path / "cut"), resume=True, progress=log)
    assert f"resumed from {last} at step 3" in log.text
    meta, ref = _meta(final), _meta(whole)
    assert meta["step"] == 6 and len(meta["losses"]) == 6
    # no dropout: the resumed run is the uninterrupted one, step for step
    assert meta["losses"] == pytest.approx(ref["losses"], rel=1e-4, abs=1e-6)
    assert [s["start"] for s in meta["segments"]] == [0, 3] and [s["end"] for s in meta["segments"]] == [3, 6]
    assert meta["train_seconds"] == pytest.approx(sum(s["seconds"] for s in meta["segments"]), abs=0.01)
    assert meta["train_seconds"] > meta["segments"][1]["seconds"] > 0
    assert [v["step"] for v in meta["val_losses"]] == [2, 4, 6] == [v["step"] for v in ref["val_losses"]]
    assert meta["val_loss"] == pytest.approx(ref["val_loss"], rel=1e-4) and meta["val_loss"] > 0
    assert T.latest_checkpoint(tmp_path / "cut") == final
    assert T.train(_recipe(dataset, tmp_path / "cut"), resume=True, progress=False) == final  # nothing left
    assert len(_meta(final)["segments"]) == 2
    # a longer run continues from final
    longer = T.train(_recipe(dataset, tmp_path / "cut", max_steps=8), resume=True, progress=False)
    assert _meta(longer)["step"] == 8 and len(_meta(longer)["losses"]) == 8
    assert not list((tmp_path / "cut").glob(".*"))  # no temporary folder left behind

    from controlagent.finetune.export import export, provenance

    adapter = export(longer, tmp_path / "a.gguf")
    record = provenance("a", adapter, longer)
    assert record["final_val_loss"] == _meta(longer)["val_loss"] and len(record["val_losses"]) == 4
    assert record["train_seconds"] == _meta(longer)["train_seconds"] and len(record["segments"]) == 3
    assert record["final_losses"] == _meta(longer)["losses"][-8:][-10:]


def test_validation_loss_is_the_token_mean_and_ignores_padding(dataset: Path, tiny: None) -> None:
    import torch

    from controlagent.finetune.prompt import PromptRenderer

    renderer = PromptRenderer(SMOLLM2)
    val = T._encode_dataset(_recipe(dataset, Path("x")), renderer, "validation", required=False)
    pad = renderer.eos_id
    renderer.close()
    assert len(val) >= 2
    model, _ = tiny_base(SMOLLM2)
    total = count = 0.0
    with torch.no_grad():
        for item in val:
            ids = torch.tensor([item["input_ids"]])
            labels = torch.tensor([item["labels"]])
            n = int((labels[:, 1:] != -100).sum())
            total += float(model(input_ids=ids, labels=labels).loss) * n
            count += n
    for batch_size in (1, 3):
        assert T.validation_loss(model, val, batch_size, pad, "cpu") == pytest.approx(total / count, rel=1e-5)
    assert T.validation_loss(model, [], 2, pad, "cpu") is None
    assert T._encode_dataset(_recipe(dataset, Path("x")), None, "test", required=False) == []


def test_a_run_without_validation_split_says_so(dataset: Path, tmp_path: Path, tiny: None) -> None:
    log = InterruptAt("never")
    final = T.train(_recipe(dataset, tmp_path / "r", max_steps=1, val_split=""), progress=log)
    assert "no validation loss" in log.text and _meta(final)["val_loss"] is None


def test_third_party_noise_is_silenced_inside_train_only() -> None:
    from transformers.utils import logging as hf_logging

    before = (hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled(), list(warnings.filters))
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with T.quiet_libraries():
            warnings.warn("Could not find a config file in /x - will assume that the vocabulary was not modified.",
                          UserWarning)
            warnings.warn("something else", UserWarning)
            assert hf_logging.get_verbosity() == logging.ERROR and not hf_logging.is_progress_bar_enabled()
        warnings.warn("Could not find a config file in /y - will assume that the vocabulary was not modified.",
                      UserWarning)
    assert [str(w.message)[:20] for w in seen] == ["something else", "Could not find a con"]
    assert (hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled(), list(warnings.filters)) == before


@pytest.mark.parametrize("path", sorted((Path(__file__).parent.parent / "finetune" / "recipes").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_shipped_recipes_load_and_train_a_registered_base_on_runs_data(path: Path) -> None:
    from controlagent.catalog.models import load_registry

    recipe = T.Recipe.load(path)
    assert load_registry().get(recipe.base).kind == "model"
    runs = (path.parent.parent.parent / "runs").resolve()
    assert Path(recipe.dataset).parent == runs and Path(recipe.out).parent == runs  # never inside the package
    assert recipe.val_limit >= 0 and (recipe.max_steps > 0 or recipe.epochs > 0)


def test_a_segment_records_how_its_dataset_was_balanced(tmp_path: Path) -> None:
    stats = {"teacher_seeds": [1018], "protocols": ["paper"], "keep": "shortest", "balance": 200, "floor": 200,
             "train": {"examples": 7}, "validation": {"examples": 2}, "all": {"examples": 9}}
    (tmp_path / "stats.json").write_text(json.dumps(stats), "utf-8")
    summary = T.dataset_summary(str(tmp_path))
    assert (summary["balance"], summary["floor"], summary["examples"]) == (200, 200, {"train": 7, "validation": 2})
    assert "all" not in summary and T.dataset_summary(str(tmp_path / "none")) == {
        "path": str(tmp_path / "none"), "examples": {"train": None, "validation": None}}


# ----------------------------------------------------------------------------- nothing of the user's is lost

def test_training_never_removes_a_folder_it_did_not_write(dataset: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from controlagent.finetune import checkpoints as C

    out = tmp_path / "out"
    files = {out / ".cache.old" / "data.txt": "mine", out / ".notes.tmp" / "n.txt": "mine too",
             out / "checkpoint-last" / "user.txt": "keep me", out / ".final.old" / "x": "and me"}
    for path, text in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    loads: list[str] = []
    monkeypatch.setattr(T, "load_base", lambda name: loads.append(name) or tiny_base(name))
    with pytest.raises(C.CheckpointError, match=r"checkpoint-last holds files no save writes \(user.txt\)"):
        T.train(_recipe(dataset, out, max_steps=2), progress=False)
    assert loads == [] and {p: p.read_text() for p in files} == files  # refused before the model loaded

    kept = out.parent / "moved-away"
    (out / "checkpoint-last").rename(kept)
    stale = out / f".final.abc{C.TMP_SUFFIX}"  # the kit's own leftover of an interrupted save
    stale.mkdir()
    (stale / C.MARKER).write_text("")
    final = T.train(_recipe(dataset, out, max_steps=2), progress=False)
    assert loads == [SMOLLM2] and not stale.exists() and C.owned(final)
    assert {p: p.read_text() for p in files if "checkpoint-last" not in str(p)} == \
        {p: t for p, t in files.items() if "checkpoint-last" not in str(p)}

    (final / "notes.md").write_text("my notes on this run")
    result = CliRunner().invoke(app, ["finetune", "train", "--config", str(_recipe_file(dataset, out))])
    assert result.exit_code == 2 and result.output.count("\n") == 1 and "notes.md" in result.output, result.output
    assert (final / "notes.md").read_text() == "my notes on this run" and len(loads) == 1


def _recipe_file(dataset: Path, out: Path) -> Path:
    path = out.parent / "recipe.toml"
    path.write_text(f'base = "{SMOLLM2}"\ndataset = "{dataset}"\nout = "{out}"\nmax_steps = 2\nmax_len = 768\n'
                    "[lora]\nr = 2\nalpha = 4.0\n[train]\nbatch_size = 2\n")
    return path


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished two-step checkpoint of the tiny model (its base: the real SmolLM2 GGUF)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(T, "load_base", tiny_base)
        return T.train(_recipe(dataset, tmp_path_factory.mktemp("trained") / "out", max_steps=2), progress=False)


def _export(*args: str) -> Any:
    result = CliRunner().invoke(app, ["finetune", "export", *args])
    assert "Traceback" not in result.output, result.output
    return result


def _digests(folder: Path) -> dict[str, str]:
    from controlagent.catalog.file_checks import sha256_file

    return {p.name: sha256_file(p) for p in sorted(folder.iterdir()) if p.is_file()}


def test_export_refuses_an_existing_out_unless_forced(trained: Path, isolated_home: Path) -> None:
    out = isolated_home / "a.gguf"
    assert _export(str(trained), "--out", str(out)).exit_code == 0
    side = out.with_suffix(".provenance.json")
    out.write_bytes(b"a user's file")
    side.write_text("a user's provenance")
    again = _export(str(trained), "--out", str(out))
    assert again.exit_code == 2 and again.output.count("\n") == 1 and "add --force" in again.output, again.output
    assert out.read_bytes() == b"a user's file" and side.read_text() == "a user's provenance"
    out.unlink()  # the provenance file alone is a user's file too
    assert _export(str(trained), "--out", str(out)).exit_code == 2 and not out.exists()
    forced = _export(str(trained), "--out", str(out), "--force")
    assert forced.exit_code == 0 and out.read_bytes()[:4] == b"GGUF" and json.loads(side.read_text())["name"] == "a"
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_export_never_writes_into_its_input_or_through_a_link(trained: Path, isolated_home: Path) -> None:
    before = _digests(trained)
    for target in (trained / "adapter_model.safetensors", trained / "new.gguf", trained):
        result = _export(str(trained), "--out", str(target), "--force")
        assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
        assert "inside the checkpoint" in result.output or "is a folder" in result.output, result.output
    assert _digests(trained) == before and not (trained / "new.gguf").exists()
    link = isolated_home / "dangling.gguf"
    link.symlink_to(isolated_home / "nowhere" / "x.gguf")
    result = _export(str(trained), "--out", str(link))
    assert result.exit_code == 2 and "symbolic link" in result.output and "does not exist" in result.output
    assert "File exists" not in result.output and not (isolated_home / "nowhere").exists()
    folder = isolated_home / "dangling-folder"
    folder.symlink_to(isolated_home / "elsewhere")
    result = _export(str(trained), "--out", str(folder / "x.gguf"))
    assert result.exit_code == 2 and "which does not exist" in result.output, result.output
    assert "File exists" not in result.output and not (isolated_home / "elsewhere").exists()


def test_export_keeps_registered_and_shipped_files_whole(trained: Path, isolated_home: Path) -> None:
    from controlagent.catalog.file_checks import sha256_file
    from controlagent.catalog.models import load_registry, locate

    out = isolated_home / "mine.gguf"
    assert _export(str(trained), "--out", str(out), "--register", "mine").exit_code == 0
    digest = sha256_file(out)
    result = _export(str(trained), "--out", str(out), "--force", "--dtype", "f32")
    assert result.exit_code == 2 and "registered adapter 'mine'" in result.output, result.output
    assert sha256_file(out) == digest
    verify = CliRunner().invoke(app, ["models", "verify", "mine"])
    assert verify.exit_code == 0, verify.output
    again = _export(str(trained), "--out", str(out), "--force", "--dtype", "f32", "--register", "mine", "--replace")
    assert again.exit_code == 0 and sha256_file(out) != digest, again.output
    assert CliRunner().invoke(app, ["models", "verify", "mine"]).exit_code == 0
    shipped = locate(load_registry().get("controlagent-smollm2-135m"))
    kept = sha256_file(shipped)
    result = _export(str(trained), "--out", str(shipped), "--force")
    assert result.exit_code == 2 and "shipped" in result.output and sha256_file(shipped) == kept, result.output
