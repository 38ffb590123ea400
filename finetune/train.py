"""LoRA supervised fine-tuning on the SFT dataset, with the base model read from its GGUF.

transformers dequantises the GGUF weights into an ordinary float model; the LoRA adapter
(peft) trains on the answer tokens only. Prompts are rendered and tokenized by
:class:`controlagent.finetune.prompt.PromptRenderer`, i.e. exactly as at inference.
torch, transformers and peft are imported here, never at ``controlagent --help``.
"""

from __future__ import annotations

import json
import math
import os
import random
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, TextIO

from controlagent.finetune.data import FinetuneError

META = "controlagent.json"
DEFAULT_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj")


@dataclass
class Recipe:
    """A training recipe (TOML); relative paths are relative to the recipe file."""

    base: str = "smollm2-135m-instruct"
    dataset: str = ""
    out: str = "runs/finetune"
    r: int = 8
    alpha: float = 16.0
    dropout: float = 0.05
    target_modules: list[str] = field(default_factory=lambda: list(DEFAULT_TARGETS))
    lr: float = 2e-4
    weight_decay: float = 0.0
    batch_size: int = 4
    max_steps: int = 0  # 0: run `epochs` epochs
    epochs: float = 1.0
    max_len: int = 1024
    seed: int = 0
    checkpoint_every: int = 100
    warmup_steps: int = 0
    decay: str = "constant"  # or "linear": down to `final_lr_fraction` of lr at the last step
    final_lr_fraction: float = 0.1
    split: str = "train"
    limit: int = 0  # first N training examples only (0: all)

    @classmethod
    def load(cls, path: str | Path) -> "Recipe":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text("utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise FinetuneError(f"cannot read recipe {path}: {exc}") from None
        flat: dict[str, Any] = {}
        for key, value in data.items():
            if isinstance(value, dict):  # [lora], [train], [data] tables
                flat.update(value)
            else:
                flat[key] = value
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(flat) - known)
        if unknown:
            raise FinetuneError(f"{path}: unknown recipe key(s) {', '.join(unknown)}")
        recipe = cls(**flat)
        for key in ("dataset", "out"):
            value = getattr(recipe, key)
            if value and not Path(value).expanduser().is_absolute():
                setattr(recipe, key, str((path.parent / value).resolve()))
        return recipe


def _threads() -> int:
    """Torch threads: ``CONTROLAGENT_TRAIN_THREADS`` when set, else the physical cores.

    On a machine shared with other work, one thread is faster than two: a thread that the
    scheduler preempts stalls its partner at every parallel region (measured: 11 s against
    40 s per step of batch 4 on 2 busy cores).
    """
    from controlagent.llm.runtime import physical_cores

    value = os.environ.get("CONTROLAGENT_TRAIN_THREADS", "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise FinetuneError(f"CONTROLAGENT_TRAIN_THREADS must be a positive integer, got {value!r}")
        return int(value)
    return max(1, physical_cores())


def load_base(name: str) -> tuple[Any, Any]:
    """The base model as a float torch model, dequantised from its registered GGUF file."""
    import torch
    from transformers import AutoModelForCausalLM

    from controlagent.models import resolve_model

    resolved = resolve_model(name)
    model = AutoModelForCausalLM.from_pretrained(str(resolved.path.parent), gguf_file=resolved.path.name,
                                                 dtype=torch.float32)
    # The GGUF quantizer only describes how the weights were read; the model is plain float now.
    if getattr(model, "hf_quantizer", None) is not None:
        model.hf_quantizer = None
    for attr in ("is_quantized", "quantization_method"):
        if attr in model.__dict__:
            delattr(model, attr)
    if getattr(model.config, "quantization_config", None) is not None:
        del model.config.quantization_config
    return model, resolved


def _encode_dataset(recipe: Recipe, renderer: Any) -> list[dict[str, list[int]]]:
    import datasets

    if not recipe.dataset:
        raise FinetuneError("the recipe names no dataset")
    try:
        dd = datasets.load_from_disk(recipe.dataset)
    except (FileNotFoundError, ValueError) as exc:
        raise FinetuneError(f"cannot load dataset {recipe.dataset}: {exc}") from None
    ds = dd[recipe.split] if isinstance(dd, datasets.DatasetDict) else dd
    rows = list(ds)
    if recipe.limit:
        rows = rows[: recipe.limit]
    encoded = [e for e in (renderer.encode(r["messages"], recipe.max_len) for r in rows) if e is not None]
    if not encoded:
        raise FinetuneError(f"no example of {recipe.dataset} fits max_len={recipe.max_len}")
    return encoded


def _batches(lengths: list[int], batch_size: int, seed: int, epoch: int, group: int = 16) -> list[list[int]]:
    """Seeded batches of similar lengths: shuffle, sort windows of ``group`` batches, shuffle batches.

    Padding to the longest item of a batch is wasted compute; grouping by length cuts it.
    """
    rng = random.Random(seed * 1_000_003 + epoch)
    order = list(range(len(lengths)))
    rng.shuffle(order)
    window = batch_size * group
    order = [i for w in range(0, len(order), window) for i in sorted(order[w: w + window], key=lengths.__getitem__)]
    batches = [order[i: i + batch_size] for i in range(0, len(order), batch_size)]
    rng.shuffle(batches)
    return batches


def lr_factor(recipe: Recipe, step: int, total: int) -> float:
    """Multiplier of the recipe's lr at ``step`` (0-based) of ``total``: linear warm-up, then
    constant, or linear decay reaching ``final_lr_fraction`` at step ``total``."""
    if recipe.decay not in ("constant", "linear"):
        raise FinetuneError(f"recipe decay must be 'constant' or 'linear', got {recipe.decay!r}")
    warm = min(1.0, (step + 1) / recipe.warmup_steps) if recipe.warmup_steps else 1.0
    if recipe.decay == "linear" and total > recipe.warmup_steps:
        done = min(max(0.0, (step - recipe.warmup_steps) / (total - recipe.warmup_steps)), 1.0)
        return warm * (1.0 - (1.0 - recipe.final_lr_fraction) * done)
    return warm


def _collate(items: list[dict[str, list[int]]], pad: int) -> dict[str, Any]:
    import torch

    width = max(len(i["input_ids"]) for i in items)
    ids = torch.full((len(items), width), pad, dtype=torch.long)
    labels = torch.full((len(items), width), -100, dtype=torch.long)
    mask = torch.zeros((len(items), width), dtype=torch.long)
    for row, item in enumerate(items):
        n = len(item["input_ids"])
        ids[row, :n] = torch.tensor(item["input_ids"])
        labels[row, :n] = torch.tensor(item["labels"])
        mask[row, :n] = 1
    return {"input_ids": ids, "labels": labels, "attention_mask": mask}


def answer_loss(model: Any, batch: dict[str, Any]) -> Any:
    """Mean cross-entropy over the answer tokens, with logits computed only where needed.

    The vocabulary projection of every prompt position is a fifth of the forward pass of
    a 135M model and feeds no loss term, so only the trailing positions from the first
    answer token on are projected (``logits_to_keep``); the value equals the full loss.
    """
    import torch.nn.functional as F

    labels = batch["labels"]
    width = labels.shape[1]
    first = max(1, int((labels != -100).int().argmax(dim=1).min()))
    keep = width - first + 1
    out = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"], logits_to_keep=keep)
    logits = out.logits[:, :-1]
    target = labels[:, width - keep + 1:]
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), target.reshape(-1), ignore_index=-100)


def _meta(recipe: Recipe, resolved: Any, model: Any, step: int, losses: list[float],
          seconds: float | None = None) -> dict[str, Any]:
    from controlagent.models import sha256_file

    cfg = model.config
    stats = Path(recipe.dataset) / "stats.json"
    return {
        "base": resolved.name, "base_sha256": sha256_file(Path(resolved.path)), "step": step,
        "recipe": asdict(recipe), "losses": losses[-50:], "train_seconds": seconds,
        "dataset": {"path": recipe.dataset,
                    "stats": json.loads(stats.read_text("utf-8")) if stats.is_file() else None},
        "architecture": {"n_head": cfg.num_attention_heads, "n_head_kv": cfg.num_key_value_heads,
                         "n_layer": cfg.num_hidden_layers, "hidden": cfg.hidden_size,
                         "model_type": cfg.model_type},
    }


def _save(model: Any, optimizer: Any, where: Path, meta: dict[str, Any]) -> None:
    import torch

    where.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(where))
    torch.save({"optimizer": optimizer.state_dict(), "step": meta["step"]}, where / "optimizer.pt")
    (where / META).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")


def latest_checkpoint(out: Path) -> Path | None:
    steps = sorted((int(p.name.split("-")[1]), p) for p in out.glob("checkpoint-*") if (p / META).is_file())
    return steps[-1][1] if steps else None


def train(recipe: Recipe, *, resume: bool = False, progress: TextIO | None | bool = True) -> Path:
    """Train the LoRA adapter; returns ``out/final`` (a peft adapter folder plus ``controlagent.json``)."""
    import torch
    from peft import LoraConfig, get_peft_model, set_peft_model_state_dict
    from safetensors.torch import load_file

    from controlagent.finetune.prompt import PromptRenderer

    progress = sys.stderr if progress is True else (progress or None)
    torch.manual_seed(recipe.seed)
    random.seed(recipe.seed)
    world = int(os.environ.get("WORLD_SIZE", "1"))  # set by `accelerate launch` / torchrun
    acc = None
    if world > 1:
        from accelerate import Accelerator

        acc = Accelerator(cpu=not torch.cuda.is_available())
    rank, main = (acc.process_index, acc.is_main_process) if acc else (0, True)
    progress = progress if main else None
    torch.set_num_threads(max(1, _threads() // world))
    device = acc.device if acc else ("cuda" if torch.cuda.is_available() else "cpu")
    out = Path(recipe.out)
    out.mkdir(parents=True, exist_ok=True)

    renderer = PromptRenderer(recipe.base)
    data = _encode_dataset(recipe, renderer)
    pad = renderer.eos_id
    renderer.close()

    lr_factor(recipe, 0, 1)  # a bad schedule fails before the model loads
    model, resolved = load_base(recipe.base)
    config = LoraConfig(r=recipe.r, lora_alpha=recipe.alpha, lora_dropout=recipe.dropout,
                        target_modules=list(recipe.target_modules), bias="none", task_type="CAUSAL_LM")
    model = get_peft_model(model, config).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=recipe.lr, weight_decay=recipe.weight_decay)

    lengths = [len(d["input_ids"]) for d in data]
    per_epoch = math.ceil(len(data) / (recipe.batch_size * world))
    total = recipe.max_steps or max(1, math.ceil(per_epoch * recipe.epochs))
    step = 0
    if resume:
        ck = latest_checkpoint(out)
        if ck is not None:
            set_peft_model_state_dict(model, load_file(str(ck / "adapter_model.safetensors")))
            state = torch.load(ck / "optimizer.pt", weights_only=True)
            optimizer.load_state_dict(state["optimizer"])
            step = int(state["step"])
            if progress:
                print(f"resumed from {ck} at step {step}", file=progress, flush=True)
    resumed = step  # a fresh scheduler counts from 0; the schedule continues where the run stopped
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(recipe, s + resumed, total))
    bare = model
    if acc:
        model, optimizer = acc.prepare(model, optimizer)

    def save(where: Path) -> None:
        if acc:
            acc.wait_for_everyone()
        if main:
            _save(bare, optimizer, where, _meta(recipe, resolved, bare, step, losses, time.perf_counter() - start))

    model.train()
    losses: list[float] = []
    start, first = time.perf_counter(), step
    while step < total:
        epoch, offset = divmod(step, per_epoch)
        batches = _batches(lengths, recipe.batch_size, recipe.seed, epoch)
        batch_ids = batches[(offset * world + rank) % len(batches)]  # each process its own batch
        batch = {k: v.to(device) for k, v in _collate([data[i] for i in batch_ids], pad).items()}
        loss = answer_loss(model, batch)
        if acc:
            acc.backward(loss)
        else:
            loss.backward()
        optimizer.step()
        schedule.step()
        optimizer.zero_grad(set_to_none=True)
        step += 1
        losses.append(float(loss.detach()))
        if progress:
            rate = (time.perf_counter() - start) / (step - first)
            print(f"step {step}/{total} loss {losses[-1]:.4f} lr {schedule.get_last_lr()[0]:.2e} "
                  f"eta {rate * (total - step):.0f}s", file=progress, flush=True)
        if recipe.checkpoint_every and step % recipe.checkpoint_every == 0 and step < total:
            save(out / f"checkpoint-{step}")
    final = out / "final"
    save(final)
    return final
