"""A recipe's ``init_adapter``: where it is, and whether a run can start from it.

``init_adapter`` names a registered LoRA adapter or a GGUF adapter file; a relative path
is read from the recipe's folder, like ``dataset`` and ``out``. :func:`init_file` checks it
(exists, a GGUF LoRA adapter of the recipe's rank, alpha and target modules) from the
file's header alone, so a wrong one is refused before the base model loads, not after.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from controlagent.finetune.errors import FinetuneError


class InitAdapterError(FinetuneError):
    """A recipe's ``init_adapter`` no run can start from."""


def is_path(value: str) -> bool:
    """Whether an ``init_adapter`` value names a file rather than a registry entry.

    >>> is_path("v4.gguf"), is_path("adapters/v4"), is_path("~/v4"), is_path("controlagent-smollm2-135m")
    (True, True, True, False)
    """
    return value.endswith(".gguf") or "/" in value or value.startswith(("~", "."))


def resolve(value: str, folder: Path) -> str:
    """``value`` with a relative path made absolute from ``folder`` (the recipe's); a name as it is."""
    if not value or not is_path(value):
        return value
    path = Path(value).expanduser()
    return str(path if path.is_absolute() else os.path.abspath(folder / path))


def init_file(init_adapter: str, r: int | None = None, alpha: float | None = None,
              target_modules: list[str] | None = None) -> Path | None:
    """The GGUF file of ``init_adapter`` (None when empty), checked from its header:
    a LoRA adapter whose rank, alpha and targets are the recipe's (when given)."""
    if not init_adapter:
        return None
    from controlagent.catalog.models import resolve_model

    where = f"init_adapter {init_adapter!r}"
    if is_path(init_adapter) or Path(init_adapter).expanduser().exists():
        path = Path(init_adapter).expanduser()
        if path.is_dir():
            raise InitAdapterError(f"{where} is a folder; give a GGUF LoRA adapter file (finetune export writes one "
                                   "from a checkpoint folder)")
        if not path.is_file():
            raise InitAdapterError(f"{where}: no such file")
    else:
        path = Path(resolve_model(init_adapter).path)
    _check_header(path, where, r, alpha, target_modules)
    return path


def _check_header(path: Path, where: str, r: int | None, alpha: float | None,
                  target_modules: list[str] | None) -> None:
    """Refuse a file that is no GGUF LoRA adapter, or one of another rank, alpha or targets."""
    import gguf

    from controlagent.finetune.export import MODULES

    with path.open("rb") as handle:
        if handle.read(4) != b"GGUF":
            raise InitAdapterError(f"{where} ({path}) is not a GGUF file")
    try:
        reader = gguf.GGUFReader(str(path))
    except (OSError, ValueError, IndexError) as exc:
        raise InitAdapterError(f"{where}: cannot read {path} as a GGUF adapter ({exc})") from None
    field = reader.get_field("adapter.lora.alpha")
    if field is None or reader.get_field("adapter.type") is None:
        raise InitAdapterError(f"{where} ({path}) is not a GGUF LoRA adapter (no adapter.lora.alpha)")
    found_alpha = float(field.parts[field.data[0]][0])
    back = {v: k.rsplit(".", 1)[-1] for k, v in MODULES.items()}
    ranks, modules = set(), set()
    for t in reader.tensors:
        m = re.fullmatch(r"blk\.\d+\.(\w+)\.weight\.lora_a", t.name)
        if m:
            ranks.add(int(t.shape[-1]))
            modules.add(back.get(m.group(1), m.group(1)))
    _match(where, r, alpha, target_modules, sorted(ranks), found_alpha, sorted(modules))


def _match(where: str, r: int | None, alpha: float | None, target_modules: list[str] | None,
           ranks: list[int], found_alpha: float, modules: list[str]) -> None:
    """Refuse an adapter whose rank, alpha or targets differ from the recipe's."""
    if not ranks:
        raise InitAdapterError(f"{where} holds no LoRA tensors")
    if (r is not None and ranks != [r]) or (alpha is not None and abs(found_alpha - alpha) > 1e-6):
        raise InitAdapterError(f"{where} has r={ranks} alpha={found_alpha:g}; the recipe says r={r} alpha={alpha}")
    if target_modules is not None and modules != sorted(set(target_modules)):
        raise InitAdapterError(f"{where} adapts {', '.join(modules)}; the recipe's target_modules are "
                               f"{', '.join(target_modules)}")

