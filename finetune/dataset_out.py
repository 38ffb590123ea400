"""Where ``finetune data`` writes its dataset: a new folder, or with ``--force`` its own older one.

An existing ``--out`` that holds anything is refused unless ``--force``; with ``--force``
it is replaced only when it holds nothing but what a build writes (``dataset_dict.json``,
``stats.json`` and the split folders of ``datasets``), so a user's folder is never
emptied. The dataset is written to a hidden folder beside ``--out`` first and renamed
into place, so a failed build leaves what was there.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from controlagent.finetune.errors import FinetuneError

#: What a build writes at the top of its folder, and inside each split folder.
TOP = frozenset({"dataset_dict.json", "stats.json", "train", "validation"})
SPLIT = frozenset({"state.json", "dataset_info.json"})


class DatasetOutError(FinetuneError):
    """An ``--out`` that ``finetune data`` refuses to write."""


def _foreign(folder: Path) -> list[str]:
    """The entries of a dataset folder that no build writes."""
    out = []
    for entry in sorted(folder.iterdir()):
        if entry.name not in TOP or entry.is_symlink():
            out.append(entry.name)
        elif entry.is_dir():
            out += [f"{entry.name}/{p.name}" for p in sorted(entry.iterdir())
                    if p.is_symlink() or not p.is_file() or not (p.name in SPLIT or p.name.endswith(".arrow"))]
        elif not entry.name.endswith(".json"):
            out.append(entry.name)
    return out


def check_out(out: Path, force: bool) -> None:
    """Refuse an ``--out`` the build must not write (before any trace is read)."""
    from controlagent.outputs.files import check_folder

    check_folder(out.parent, "--out's folder")
    if out.is_symlink():
        raise DatasetOutError(f"--out {out} is a symbolic link; give a folder path (nothing is written through a link)")
    if out.exists() and not out.is_dir():
        raise DatasetOutError(f"--out {out} exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return
    extra = _foreign(out)
    if extra:
        raise DatasetOutError(f"--out {out} holds files finetune data does not write ({', '.join(extra[:3])}); "
                              "choose another --out")
    if not force:
        raise DatasetOutError(f"--out {out} holds a dataset already; add --force to replace it, or choose another --out")


def save(dataset: Any, stats_text: str, out: Path, force: bool) -> None:
    """Write ``dataset`` (a ``datasets.DatasetDict``) and ``stats.json`` as ``out``, replacing an older build."""
    check_out(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".building"))
    try:
        dataset.save_to_disk(str(tmp))
        (tmp / "stats.json").write_text(stats_text, encoding="utf-8")
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".replaced"))
            os.replace(out, old)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old)
