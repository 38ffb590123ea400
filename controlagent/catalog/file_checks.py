"""Whether a model file is intact: its sha256, checked once per process and remembered while unchanged.

A successful check is kept in this process (by path, inode, size, mtime and ctime) and
in ``verified.json`` in the cache folder (by path, size, mtime and ctime), which only
feeds ``models list``; a file that changes is hashed again. :func:`gguf_kind` reads
what a GGUF file says it is.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from pathlib import Path
from typing import Any

from controlagent.catalog.config import cache_dir
from controlagent.errors import ModelError
from controlagent.catalog.gguf_header import GGUFError, describe

#: Bytes read at a time when a file is hashed or assembled.
BLOCK = 1 << 20


def verify_file(
    path: Path, sha256: str, size: int | None = None, *, label: str | None = None, force: bool = False
) -> None:
    """Check `path` against an expected size and sha256.

    The file is hashed on its first check in each process (a file hashed earlier in
    this process is trusted while its inode, size, mtime and ctime are unchanged); the
    record in the cache folder only feeds ``models list``. `force` hashes again.

    Raises
    ------
    ModelError
        On any mismatch; the message names the file and both hashes.
    """
    name = label or path.name
    actual_size = path.stat().st_size
    if size is not None and actual_size != size:
        raise ModelError(
            f"model {name!r}: {path} has {actual_size} bytes but the registry expects {size}; "
            "the file is corrupted or was replaced, refusing to load it"
        )
    if not force and _hashed_here.get(_identity(path)) == sha256:
        if not remembered(path, sha256):
            remember(path, sha256)
        return
    digest = file_sha256(path, force=True)
    if digest != sha256:
        _forget(path)
        raise ModelError(
            f"model {name!r}: sha256 of {path} is {digest}, the registry expects {sha256}; "
            "the file is corrupted or was replaced, refusing to load it"
        )
    remember(path, digest)


def sha256_file(path: Path) -> str:
    """The hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while block := handle.read(BLOCK):
            digest.update(block)
    return digest.hexdigest()


_record_lock = threading.Lock()
#: sha256 of the files hashed in this process, by :func:`_identity`.
_hashed_here: dict[tuple[Any, ...], str] = {}


def _identity(path: Path) -> tuple[Any, ...]:
    info = path.stat()
    return (str(path.resolve()), info.st_dev, info.st_ino, info.st_size, info.st_mtime_ns, info.st_ctime_ns)


def file_sha256(path: Path, *, force: bool = False) -> str:
    """The sha256 of `path`, hashed once per process while the file is unchanged."""
    key = _identity(path)
    if force or key not in _hashed_here:
        _hashed_here[key] = sha256_file(path)
    return _hashed_here[key]


def _record_file() -> Path:
    return cache_dir() / "verified.json"


def _fingerprint(path: Path) -> dict[str, Any]:
    info = path.stat()
    return {"size": info.st_size, "mtime_ns": info.st_mtime_ns, "ctime_ns": info.st_ctime_ns}


def _read_record() -> dict[str, Any]:
    try:
        data = json.loads(_record_file().read_text("utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def remembered(path: Path, sha256: str) -> bool:
    """True when `path` was hashed to `sha256` and has not changed since."""
    seen = _read_record().get(str(path.resolve()))
    return isinstance(seen, dict) and seen == {**_fingerprint(path), "sha256": sha256}


def remember(path: Path, sha256: str) -> None:
    """Record a successful hash check of `path` (best effort: a read-only cache is fine)."""
    _hashed_here[_identity(path)] = sha256
    _update_record(str(path.resolve()), {**_fingerprint(path), "sha256": sha256})


def _forget(path: Path) -> None:
    """Drop every record of `path` after a failed check."""
    for key in [k for k in _hashed_here if k[0] == str(path.resolve())]:
        del _hashed_here[key]
    _update_record(str(path.resolve()), None)


def _update_record(key: str, value: dict[str, Any] | None) -> None:
    with _record_lock:
        record = _read_record()
        if value is None:
            if key not in record:
                return
            del record[key]
        else:
            record[key] = value
        target = _record_file()
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            temporary = target.with_name(f"{target.name}.{os.getpid()}.tmp")
            temporary.write_text(json.dumps(record, indent=1, sort_keys=True), "utf-8")
            os.replace(temporary, target)
        except OSError:
            pass


_described: dict[tuple[Any, ...], tuple[str, str | None]] = {}


def gguf_kind(path: Path) -> tuple[str, str | None]:
    """``(kind, architecture)`` from the GGUF metadata of `path` (see :func:`controlagent.catalog.gguf_header.describe`)."""
    try:
        key = _identity(path)
        if key not in _described:
            _described[key] = describe(path)
        return _described[key]
    except GGUFError as exc:
        raise ModelError(str(exc)) from None
    except OSError as exc:
        raise ModelError(f"cannot read {path}: {exc.strerror or exc}") from None


def check_gguf(path: Path) -> None:
    """Refuse a file that does not start with the GGUF magic bytes."""
    with path.open("rb") as handle:
        if handle.read(4) != b"GGUF":
            raise ModelError(f"{path} is not a GGUF file")
