"""Training checkpoints on disk: written atomically, found again by their step.

A checkpoint folder holds the LoRA weights, the optimizer state and :data:`META`, the
run's metadata (step, recipe, losses, base model); ``--resume`` continues from the
newest complete one (:func:`latest_checkpoint`).

The kit removes or replaces only folders it wrote itself (:func:`owned`): a checkpoint
folder holding just the files a save writes, or a temporary folder whose name ends in
:data:`TMP_SUFFIX` or :data:`OLD_SUFFIX` and that carries the :data:`MARKER` file. Anything
else in the way (a user's file in ``final/``, a folder of that name the kit did not
write) is refused before the model loads (:func:`check_targets`), never deleted.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from controlagent.finetune.errors import FinetuneError

#: The metadata file of a checkpoint (and of the exported adapter's provenance).
META = "controlagent.json"
#: The state at the last step of an interrupted segment (Ctrl-C, SIGTERM); ``--resume`` takes the newest state.
LAST = "checkpoint-last"
#: The files a save writes into a checkpoint folder (peft's three, the optimizer state, :data:`META`).
FILES = frozenset({"adapter_model.safetensors", "adapter_config.json", "README.md", "optimizer.pt", META})
#: The file that marks a temporary or replaced folder as the kit's own.
MARKER = ".controlagent-checkpoint"
#: How the names of the kit's temporary and replaced folders end (no user folder is called so).
TMP_SUFFIX, OLD_SUFFIX = ".controlagent-tmp", ".controlagent-old"


class CheckpointError(FinetuneError):
    """A folder the kit would have to replace holds something it did not write."""


def foreign(folder: Path) -> list[str]:
    """The entries of ``folder`` a save does not write (``[folder.name]`` when it is no plain folder)."""
    if folder.is_symlink() or not folder.is_dir():
        return [folder.name]
    return sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir()
                  if p.name not in FILES | {MARKER} or p.is_symlink() or not p.is_file())


def owned(folder: Path) -> bool:
    """Whether ``folder`` is the kit's to remove or replace: it holds only files a save writes,
    and either :data:`META` (a checkpoint) or :data:`MARKER` (a temporary folder)."""
    return not foreign(folder) and ((folder / META).is_file() or (folder / MARKER).is_file())


def check_targets(paths: list[Path]) -> None:
    """Refuse (CheckpointError, one line) when one of ``paths``, which a run would replace, exists
    and is not the kit's own (:func:`owned`)."""
    for path in paths:
        if (path.exists() or path.is_symlink()) and not owned(path):
            extra = foreign(path)
            what = "is not a folder" if extra == [path.name] else f"holds files no save writes ({', '.join(extra[:3])})"
            raise CheckpointError(f"{path} {what}; training would replace it: move it away or choose another out")


def remove_owned(folder: Path) -> None:
    """Remove ``folder`` if it is the kit's own (:func:`owned`); anything else is left as it is."""
    if owned(folder):
        shutil.rmtree(folder)


def clean_stale(out: Path) -> None:
    """Remove the temporary and replaced folders an interrupted save left in ``out`` (the kit's only)."""
    for stale in [*out.glob(f".*{TMP_SUFFIX}"), *out.glob(f".*{OLD_SUFFIX}")]:
        if (stale / MARKER).is_file():
            remove_owned(stale)


def save_checkpoint(model: Any, optimizer: Any, where: Path, meta: dict[str, Any]) -> None:
    """Write a checkpoint atomically: into a new marked hidden folder, then renamed over ``where``.

    A folder already at ``where`` is replaced only when it is the kit's own (:func:`owned`).
    """
    import torch

    check_targets([where])
    where.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=where.parent, prefix=f".{where.name}.", suffix=TMP_SUFFIX))
    (tmp / MARKER).write_text("a checkpoint being written by controlagent finetune train\n", encoding="utf-8")
    model.save_pretrained(str(tmp))
    torch.save({"optimizer": optimizer.state_dict(), "step": meta["step"]}, tmp / "optimizer.pt")
    (tmp / META).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    old = None
    if where.exists():
        old = Path(tempfile.mkdtemp(dir=where.parent, prefix=f".{where.name}.", suffix=OLD_SUFFIX))
        os.replace(where, old)  # an empty folder is replaced by the old checkpoint
        (old / MARKER).write_text("a replaced checkpoint, removed by controlagent finetune train\n", encoding="utf-8")
    (tmp / MARKER).unlink()
    os.replace(tmp, where)
    if old is not None:
        remove_owned(old)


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
