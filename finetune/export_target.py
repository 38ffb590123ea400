"""Where ``finetune export`` may write: never over a file unasked, never into its own input.

:func:`check_target` runs before anything is written. An existing ``--out`` (or its
``NAME.provenance.json``) is replaced only with ``--force``; a path inside the checkpoint
folder being read, the base model's file, a shipped model's file or a registered adapter's
file (unless that adapter is being registered again under ``--force``) is refused; so is
a symbolic link, dangling or not (nothing is written through a link). The adapter is
written to a new hidden file beside ``--out`` and renamed over it
(:func:`replace_atomically`).
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path

from controlagent.finetune.errors import FinetuneError

#: Registry names ``models add`` accepts (letters, digits, ``.``, ``_``, ``-``).
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class ExportTargetError(FinetuneError):
    """An ``--out`` that ``finetune export`` refuses to write."""


def provenance_path(adapter: str | Path) -> Path:
    """The provenance file kept beside an adapter: ``NAME.provenance.json``."""
    return Path(adapter).with_suffix(".provenance.json")


def _same(a: Path, b: Path) -> bool:
    """Whether two paths name one file (the same path, or links to one inode)."""
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def _link(out: Path) -> str:
    """The sentence refusing a symbolic link at ``out``."""
    target = os.readlink(out)
    if not out.exists():
        return (f"--out {out} is a symbolic link to {target}, which does not exist; give the path of a plain file "
                "(export writes nothing through a link)")
    return f"--out {out} is a symbolic link to {target}; give the path of a plain file (export writes nothing " \
           "through a link)"


def check_target(checkpoint: Path, out: Path, *, force: bool = False, register_as: str | None = None,
                 base: Path | None = None) -> None:
    """Refuse an ``--out`` that export must not write (ExportTargetError, one line)."""
    from controlagent.outputs.files import check_folder

    check_folder(out.parent, "--out's folder")
    side = provenance_path(out)
    for path in (out, side):
        if path.is_symlink():
            raise ExportTargetError(_link(path) if path == out else f"{path} is a symbolic link; export writes "
                                    "nothing through a link: remove it or choose another --out")
        if path.is_dir():
            raise ExportTargetError(f"{path} is a folder; --out names the GGUF file to write, e.g. {out / 'adapter.gguf'}"
                                    if path == out else f"{path} is a folder; choose another --out")
        if path.exists() and not path.is_file():
            raise ExportTargetError(f"{path} is not a regular file; choose another --out")
    inside = checkpoint.resolve()
    if any(p == inside or inside in p.parents for p in (out.resolve(), side.resolve())) or \
            any(_same(out, f) for f in (checkpoint.iterdir() if checkpoint.is_dir() else ())):
        raise ExportTargetError(f"--out {out} lies inside the checkpoint {checkpoint} that export reads; write the "
                                "adapter elsewhere")
    if base is not None and _same(out, base):
        raise ExportTargetError(f"--out {out} is the base model's file; write the adapter elsewhere")
    _check_registered(out, side, force, register_as)
    for path in (out, side):
        if path.exists() and not force:
            raise ExportTargetError(f"{path} exists; add --force to replace it (and its provenance file), or choose "
                                    "another --out")


def _check_registered(out: Path, side: Path, force: bool, register_as: str | None) -> None:
    """Refuse writing over a registered model's file or provenance, but for re-registering it."""
    from controlagent.catalog.models import load_registry, locate

    for entry in load_registry().entries.values():
        located = locate(entry)
        if located is None or not (_same(out, located) or _same(side, provenance_path(located))):
            continue
        if entry.origin == "shipped":
            raise ExportTargetError(f"--out {out} is the file of the shipped {entry.kind} {entry.name!r}; write the "
                                    "adapter elsewhere")
        if not (force and register_as == entry.name):
            raise ExportTargetError(f"--out {out} is the file of the registered {entry.kind} {entry.name!r}; replacing "
                                    f"it would break `models verify`: write elsewhere, or re-register it with "
                                    f"--register {entry.name} --replace --force")


def check_register(name: str, replace: bool) -> None:
    """Refuse a ``--register`` name that registration would refuse, before any file is written."""
    from controlagent.catalog.models import load_registry

    if not NAME.match(name):
        raise ExportTargetError(f"invalid model name {name!r}: use letters, digits, '.', '_' and '-'")
    existing = load_registry().entries.get(name)
    if existing is not None and (existing.origin == "shipped" or not replace):
        why = "is a shipped model" if existing.origin == "shipped" else "exists (use --replace)"
        raise ExportTargetError(f"model name {name!r} {why}")


@contextlib.contextmanager
def replace_atomically(out: Path) -> Iterator[Path]:
    """A new hidden file beside ``out`` to write; renamed over ``out`` when the block ends well,
    removed when it fails (so ``out`` is either the old file or the whole new one)."""
    fd, name = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
