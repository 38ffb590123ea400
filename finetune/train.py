"""LoRA supervised fine-tuning on the SFT dataset, with the base model read from its GGUF.

transformers dequantises the GGUF weights into an ordinary float model; the LoRA adapter
(peft) trains on the answer tokens only. Prompts are rendered and tokenized by
:class:`controlagent.finetune.prompt.PromptRenderer`, i.e. exactly as at inference.
torch, transformers and peft are imported here, never at ``controlagent --help``.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import random
import signal
import sys
import threading
import time
import tomllib
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, TextIO

from controlagent.finetune.checkpoints import (LAST, META, check_targets, clean_stale, latest_checkpoint, remove_owned,
                                              save_checkpoint)
from controlagent.finetune.data import FinetuneError
from controlagent.finetune.init_adapter import init_file as check_init
from controlagent.finetune.init_adapter import resolve as resolve_init
from controlagent.outputs.files import check_folder

DEFAULT_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj")
#: Third-party warnings that say nothing about the run; silenced inside :func:`train` only.
#: (peft warns at every save that a base loaded from a GGUF folder has no config file.)
KNOWN_WARNINGS = (
    r"Could not find a config file in .* - will assume that the vocabulary was not modified",
)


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
    val_split: str = "validation"  # loss reported at each checkpoint and at the end ("": none)
    val_limit: int = 0  # first N validation examples only (0: all)
    init_adapter: str = ""  # a GGUF LoRA adapter (registry name or file) to start from, not zeros

    @classmethod
    def load(cls, path: str | Path) -> "Recipe":
        from controlagent.catalog.config import read_settings_text

        path = Path(path)
        text = read_settings_text(path, "recipe", FinetuneError)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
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
        recipe.check(str(path))
        for key in ("dataset", "out"):
            value = getattr(recipe, key)
            if value and not Path(value).expanduser().is_absolute():  # links kept: a dangling one is named later
                setattr(recipe, key, os.path.abspath(path.parent / value))
        recipe.init_adapter = resolve_init(recipe.init_adapter, path.parent)  # a registry name stays a name
        return recipe


    def check(self, where: str = "recipe") -> None:
        """Refuse values no training run can use (FinetuneError naming the key), before any model loads."""
        def bad(key: str, what: str) -> None:
            raise FinetuneError(f"{where}: {key} must be {what}, got {getattr(self, key)!r}")

        for key in ("base", "dataset", "out", "split", "val_split", "decay", "init_adapter"):
            if not isinstance(getattr(self, key), str):
                bad(key, "a string")
        if self.decay not in ("constant", "linear"):
            bad("decay", "'constant' or 'linear'")
        if not (isinstance(self.target_modules, list) and self.target_modules
                and all(isinstance(m, str) and m for m in self.target_modules)):
            bad("target_modules", "a non-empty list of module names")
        for key, low, high in (("r", 1, 4096), ("batch_size", 1, 65_536), ("max_steps", 0, 10**9),
                               ("max_len", 16, 1 << 20), ("seed", 0, 2**32 - 1), ("checkpoint_every", 1, 10**9),
                               ("warmup_steps", 0, 10**9), ("limit", 0, 10**12), ("val_limit", 0, 10**12)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                bad(key, f"a whole number within [{low}, {high}]")
        for key, low, high, closed in (("lr", 0.0, 10.0, False), ("alpha", 0.0, 1e6, False),
                                       ("epochs", 0.0, 1e6, False), ("dropout", 0.0, 1.0, None),
                                       ("weight_decay", 0.0, 1e3, True), ("final_lr_fraction", 0.0, 1.0, True)):
            value = getattr(self, key)
            number = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            inside = number and (low <= value <= high if closed else low < value <= high if closed is False
                                 else low <= value < high)
            if not inside:
                interval = {True: f"[{low:g}, {high:g}]", False: f"({low:g}, {high:g}]", None: f"[{low:g}, {high:g})"}
                bad(key, f"a finite number within {interval[closed]}")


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

    from controlagent.catalog.models import resolve_model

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


def _encode_dataset(recipe: Recipe, renderer: Any, split: str | None = None,
                    required: bool = True) -> list[dict[str, list[int]]]:
    """The encoded examples of one split (default the training one); [] for a missing optional split."""
    import datasets

    if not recipe.dataset:
        raise FinetuneError("the recipe names no dataset")
    try:
        dd = datasets.load_from_disk(recipe.dataset)
    except (FileNotFoundError, ValueError) as exc:
        raise FinetuneError(f"cannot load dataset {recipe.dataset}: {exc}") from None
    split = split or recipe.split
    if isinstance(dd, datasets.DatasetDict):
        if split not in dd:
            if required:
                raise FinetuneError(f"dataset {recipe.dataset} has no {split!r} split (it has {', '.join(dd)})")
            return []
        ds = dd[split]
    elif required:
        ds = dd
    else:
        return []
    rows = list(ds)
    cap = recipe.limit if required else recipe.val_limit
    if cap:
        rows = rows[:cap]
    encoded = [e for e in (renderer.encode(r["messages"], recipe.max_len) for r in rows) if e is not None]
    if not encoded and required:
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


def validation_loss(model: Any, data: list[dict[str, list[int]]], batch_size: int, pad: int,
                    device: Any) -> float | None:
    """Mean loss per answer token over ``data`` (no gradient, dropout off); None without data."""
    import torch

    if not data:
        return None
    was_training = model.training
    model.eval()
    order = sorted(range(len(data)), key=lambda i: len(data[i]["input_ids"]))  # little padding
    total, count = 0.0, 0
    try:
        with torch.no_grad():
            for i in range(0, len(order), batch_size):
                batch = _collate([data[j] for j in order[i: i + batch_size]], pad)
                n = int((batch["labels"][:, 1:] != -100).sum())  # the tokens the (shifted) loss averages over
                loss = answer_loss(model, {k: v.to(device) for k, v in batch.items()})
                total += float(loss) * n
                count += n
    finally:
        model.train(was_training)
    return total / count if count else None


@dataclass
class History:
    """What a training run did over all its segments (a resumed run continues it)."""

    losses: list[float] = field(default_factory=list)  # one per step, from step 1
    val_losses: list[dict[str, float]] = field(default_factory=list)  # {"step", "loss"}
    segments: list[dict[str, Any]] = field(default_factory=list)  # {"start", "end", "seconds", "dataset"}

    @property
    def seconds(self) -> float:
        return sum(s["seconds"] for s in self.segments)

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> "History":
        segments = meta.get("segments")
        if segments is None:  # a checkpoint written before histories were kept
            segments = [{"start": 0, "end": meta.get("step", 0), "seconds": meta.get("train_seconds") or 0.0}]
        return cls(list(meta.get("losses", [])), list(meta.get("val_losses", [])), list(segments))


def dataset_summary(path: str) -> dict[str, Any]:
    """What a segment trained on: the dataset and, from its ``stats.json``, the sources,
    seeds and counts (so each round of expert iteration is on record)."""
    stats_file = Path(path) / "stats.json"
    stats = json.loads(stats_file.read_text("utf-8")) if stats_file.is_file() else {}
    keys = ("teacher_seeds", "protocols", "trajectories", "keep", "balance", "floor", "per_source")
    return {"path": path, **{k: stats[k] for k in keys if k in stats},
            "examples": {k: (stats.get(k) or {}).get("examples") for k in ("train", "validation")}}


def init_file(recipe: Recipe) -> Path | None:
    """The GGUF file of ``recipe.init_adapter`` (a registered adapter's name or a path), checked
    against the recipe's rank, alpha and target modules (:func:`controlagent.finetune.init_adapter.init_file`)."""
    return check_init(recipe.init_adapter, recipe.r, recipe.alpha, list(recipe.target_modules))


def _init_record(recipe: Recipe) -> dict[str, Any] | None:
    """Which adapter a run started from (name and sha256), for the provenance."""
    from controlagent.catalog.file_checks import sha256_file

    path = init_file(recipe)
    return {"adapter": recipe.init_adapter, "sha256": sha256_file(path)} if path else None


def initialise(model: Any, recipe: Recipe) -> None:
    """Load ``recipe.init_adapter``'s weights into the fresh LoRA ``model`` (rank and alpha must match)."""
    import torch
    from peft import set_peft_model_state_dict

    from controlagent.finetune.export import adapter_state

    path = init_file(recipe)
    if path is None:
        return
    state, alpha = adapter_state(path, architecture(model.config))
    ranks = {v.shape[0] for k, v in state.items() if ".lora_A." in k}
    if ranks != {recipe.r} or abs(alpha - recipe.alpha) > 1e-6:
        raise FinetuneError(f"init_adapter {recipe.init_adapter!r} has r={sorted(ranks)} alpha={alpha:g}; "
                            f"the recipe says r={recipe.r} alpha={recipe.alpha:g}")
    own = {k.replace(".default", "") for k in model.state_dict() if ".lora_" in k}
    if set(state) != own:
        missing = sorted(own - set(state))[:2] or sorted(set(state) - own)[:2]
        raise FinetuneError(f"init_adapter {recipe.init_adapter!r} does not match the recipe's "
                            f"target_modules (e.g. {', '.join(missing)})")
    set_peft_model_state_dict(model, {k: torch.from_numpy(v) for k, v in state.items()})


def architecture(cfg: Any) -> dict[str, Any]:
    """The base model's shape a checkpoint records (heads for the Q/K row order, layers, width)."""
    return {"n_head": cfg.num_attention_heads, "n_head_kv": cfg.num_key_value_heads,
            "n_layer": cfg.num_hidden_layers, "hidden": cfg.hidden_size, "model_type": cfg.model_type}


def _meta(recipe: Recipe, resolved: Any, model: Any, step: int, history: History,
          init: dict[str, Any] | None) -> dict[str, Any]:
    from controlagent.catalog.file_checks import sha256_file

    cfg = model.config
    stats = Path(recipe.dataset) / "stats.json"
    return {
        "base": resolved.name, "base_sha256": sha256_file(Path(resolved.path)), "step": step,
        "recipe": asdict(recipe), "losses": history.losses, "train_seconds": round(history.seconds, 3),
        "segments": history.segments, "val_losses": history.val_losses,
        "val_loss": history.val_losses[-1]["loss"] if history.val_losses else None,
        "init_adapter": init,
        "dataset": {"path": recipe.dataset,
                    "stats": json.loads(stats.read_text("utf-8")) if stats.is_file() else None},
        "architecture": architecture(cfg),
    }


@contextlib.contextmanager
def quiet_libraries() -> Iterator[None]:
    """Silence the known third-party warnings, transformers' info logging and its progress bars.

    Scoped: filters, verbosity and progress bars are restored on exit.
    """
    from transformers.utils import logging as hf_logging

    verbosity, bars = hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled()
    patched = None
    try:
        from transformers import modeling_gguf_pytorch_utils as gguf_utils  # its own tqdm bar

        patched = (gguf_utils, gguf_utils.tqdm)
        gguf_utils.tqdm = functools.partial(gguf_utils.tqdm, disable=True)
    except (ImportError, AttributeError):
        pass
    with warnings.catch_warnings():
        for pattern in KNOWN_WARNINGS:
            warnings.filterwarnings("ignore", message=pattern)
        hf_logging.set_verbosity_error()
        hf_logging.disable_progress_bar()
        try:
            yield
        finally:
            hf_logging.set_verbosity(verbosity)
            if bars:
                hf_logging.enable_progress_bar()
            if patched is not None:
                patched[0].tqdm = patched[1]


@contextlib.contextmanager
def _stop_requests(enabled: bool = True) -> Iterator[threading.Event]:
    """An event set by the first SIGINT/SIGTERM (a second SIGINT interrupts at once).

    Off (signals keep their handlers) outside the main thread and when ``enabled`` is false:
    data-parallel processes could notice a signal at different steps and wait on each other.
    """
    stop = threading.Event()
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: Any) -> None:
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def train(recipe: Recipe, *, resume: bool = False, progress: TextIO | None | bool = True) -> Path:
    """Train the LoRA adapter; returns ``out/final`` (a peft adapter folder plus ``controlagent.json``).

    The validation split's loss is computed at every checkpoint and at the end. With
    ``resume`` the newest saved state (:func:`latest_checkpoint`) is continued, and its
    loss history and training time are carried on. A first Ctrl-C (or SIGTERM) stops at
    the end of the current step, saves ``checkpoint-last`` and raises ``KeyboardInterrupt``.
    """
    recipe.check()  # also the values a command line put over the recipe file's (--max-steps)
    init_file(recipe)  # a missing or wrong init_adapter fails before any data or model loads
    with quiet_libraries():
        return _train(recipe, resume, sys.stderr if progress is True else (progress or None))


def _train(recipe: Recipe, resume: bool, progress: TextIO | None) -> Path:
    import torch
    from peft import LoraConfig, get_peft_model, set_peft_model_state_dict
    from safetensors.torch import load_file

    from controlagent.finetune.prompt import PromptRenderer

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
    out = check_folder(recipe.out, "training out folder")
    out.mkdir(parents=True, exist_ok=True)

    renderer = PromptRenderer(recipe.base)
    data = _encode_dataset(recipe, renderer)
    val = _encode_dataset(recipe, renderer, recipe.val_split, required=False) if recipe.val_split and main else []
    pad = renderer.eos_id
    renderer.close()
    if progress and main and not val:
        why = f"the dataset has no {recipe.val_split!r} split" if recipe.val_split else "val_split is empty"
        print(f"{why}: no validation loss", file=progress, flush=True)

    lr_factor(recipe, 0, 1)  # a bad schedule fails before the model loads
    per_epoch = math.ceil(len(data) / (recipe.batch_size * world))
    total = recipe.max_steps or max(1, math.ceil(per_epoch * recipe.epochs))
    steps = [(p, p.name.removeprefix("checkpoint-")) for p in out.glob("checkpoint-*")]
    replaced = [p for p, k in steps if k.isdigit() and 0 < int(k) < total and int(k) % recipe.checkpoint_every == 0]
    check_targets([out / "final", out / LAST, *replaced])  # the folders this run would replace
    model, resolved = load_base(recipe.base)
    config = LoraConfig(r=recipe.r, lora_alpha=recipe.alpha, lora_dropout=recipe.dropout,
                        target_modules=list(recipe.target_modules), bias="none", task_type="CAUSAL_LM")
    model = get_peft_model(model, config).to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=recipe.lr, weight_decay=recipe.weight_decay)

    lengths = [len(d["input_ids"]) for d in data]
    step = 0
    history = History()
    if main:
        clean_stale(out)  # only the marked temporary folders of the kit's own interrupted saves
        if not resume:
            remove_owned(out / LAST)  # an older run's interrupted state is not this run's
    ck = latest_checkpoint(out) if resume else None
    if ck is not None:
        set_peft_model_state_dict(model, load_file(str(ck / "adapter_model.safetensors")))
        state = torch.load(ck / "optimizer.pt", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        step = int(state["step"])
        history = History.from_meta(json.loads((ck / META).read_text("utf-8")))
        if progress:
            print(f"resumed from {ck} at step {step}", file=progress, flush=True)
        if ck.name == "final" and step >= total:
            return ck  # nothing left to train
    else:
        initialise(model, recipe)  # in place: the optimizer holds these same tensors
    init = _init_record(recipe)  # hashed once, recorded at every save
    resumed = step  # a fresh scheduler counts from 0; the schedule continues where the run stopped
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(recipe, s + resumed, total))
    bare = model
    if acc:
        model, optimizer = acc.prepare(model, optimizer)
    history.segments.append({"start": step, "end": step, "seconds": 0.0, "dataset": dataset_summary(recipe.dataset)})
    start, first = time.perf_counter(), step

    def save(where: Path, score: bool = True) -> None:
        if acc:
            acc.wait_for_everyone()
        if main:
            history.segments[-1].update(end=step, seconds=round(time.perf_counter() - start, 3))
            if score and val and not (history.val_losses and history.val_losses[-1]["step"] == step):
                loss = validation_loss(bare, val, recipe.batch_size, pad, device)
                history.val_losses.append({"step": step, "loss": loss})
                if progress and loss is not None:
                    print(f"step {step}/{total} val_loss {loss:.4f} ({len(val)} validation examples)",
                          file=progress, flush=True)
            save_checkpoint(bare, optimizer, where, _meta(recipe, resolved, bare, step, history, init))

    model.train()
    with _stop_requests(enabled=acc is None) as stop:
        while step < total:
            if stop.is_set():
                save(out / LAST, score=False)
                if progress:
                    print(f"interrupted at step {step}/{total}; saved {out / LAST}; continue with --resume",
                          file=progress, flush=True)
                raise KeyboardInterrupt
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
            history.losses.append(float(loss.detach()))
            if progress:
                rate = (time.perf_counter() - start) / (step - first)
                print(f"step {step}/{total} loss {history.losses[-1]:.4f} lr {schedule.get_last_lr()[0]:.2e} "
                      f"eta {rate * (total - step):.0f}s", file=progress, flush=True)
            if recipe.checkpoint_every and step % recipe.checkpoint_every == 0 and step < total:
                save(out / f"checkpoint-{step}")
    final = out / "final"
    save(final)
    return final
