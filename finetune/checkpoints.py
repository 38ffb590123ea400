"""Training checkpoints on disk: written atomically, found again by their step.

A checkpoint folder holds the LoRA weights, the optimizer state and :data:`META`, the
run's metadata (step, recipe, losses, base model); ``--resume`` continues from the
newest complete one (:func:`latest_checkpoint`).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

#: The metadata file of a checkpoint (and of the exported adapter's provenance).
META = "controlagent.json"
#: The state at the last step of an interrupted segment (Ctrl-C, SIGTERM); ``--resume`` takes the newest state.
LAST = "checkpoint-last"


def save_checkpoint(model: Any, optimizer: Any, where: Path, meta: dict[str, Any]) -> None:
    """Write a checkpoint atomically: into a hidden folder, then renamed over ``where``."""
    import torch

    tmp, old = where.with_name(f".{where.name}.tmp"), where.with_name(f".{where.name}.old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save_pretrained(str(tmp))
    torch.save({"optimizer": optimizer.state_dict(), "step": meta["step"]}, tmp / "optimizer.pt")
    (tmp / META).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    shutil.rmtree(old, ignore_errors=True)
    if where.exists():
        os.replace(where, old)
    os.replace(tmp, where)
    shutil.rmtree(old, ignore_errors=True)


def checkpoint_step(path: Path) -> int | None:
    """The step a complete checkpoint folder holds (None when it is not one)."""
    if not all((path / f).is_file() for f in (META, "optimizer.pt", "adapter_model.safetensors")):
        return None
    try:
        return int(json.loads((path / META).read_text("utf-8"))["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def latest_checkpoint(out: Path) -> Path | None:
    """The newest saved state under ``out``: ``checkpoint-N``, ``checkpoint-last`` or ``final``.

    A checkpoint folder was left behind at the step it was written; ``checkpoint-last``
    holds an interrupted segment's last step and ``final`` the end of a finished one.
    """
    found = [(step, p) for p in [*out.glob("checkpoint-*"), out / "final"]
             if p.is_dir() and (step := checkpoint_step(p)) is not None]
    return max(found, key=lambda sp: (sp[0], sp[1].name == "final"))[1] if found else None
