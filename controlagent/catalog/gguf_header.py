"""Read the metadata header of a GGUF file in pure Python, before llama.cpp ever sees the file.

llama.cpp trusts what it is given: a full model passed as a LoRA adapter, or an adapter
for another architecture, crashes the process instead of raising. The few metadata keys
that say what a file is (``general.type``, ``general.architecture``, ``adapter.type``)
are read here so that such a file is refused with a message first.

Only scalar values are returned; arrays (the tokenizer's vocabulary) are skipped. Every
length is checked against the file size and a few hard caps, so a corrupt or hostile
header ends in :class:`GGUFError`, never in a huge allocation or a hang.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Collection
from pathlib import Path
from typing import Any, BinaryIO

from controlagent.errors import ControlAgentError

MAGIC = b"GGUF"
#: Metadata entries and key bytes a header may have before it is refused as corrupt.
MAX_KEYS = 1_000_000
MAX_KEY_BYTES = 65_536
#: Longest string value returned (longer ones, e.g. chat templates, are skipped unless asked for).
MAX_VALUE_BYTES = 1 << 20

_SCALARS = {0: "<B", 1: "<b", 2: "<H", 3: "<h", 4: "<I", 5: "<i", 6: "<f", 7: "<?", 10: "<Q", 11: "<q", 12: "<d"}
_STRING, _ARRAY = 8, 9


class GGUFError(ControlAgentError):
    """A file is not a readable GGUF file."""


class _Reader:
    def __init__(self, handle: BinaryIO, size: int, where: Path) -> None:
        self.handle, self.size, self.where = handle, size, where

    def need(self, count: int) -> None:
        if count < 0 or self.handle.tell() + count > self.size:
            raise GGUFError(f"{self.where}: the GGUF header is truncated or corrupt")

    def read(self, count: int) -> bytes:
        self.need(count)
        return self.handle.read(count)

    def skip(self, count: int) -> None:
        self.need(count)
        self.handle.seek(count, os.SEEK_CUR)

    def unpack(self, fmt: str) -> Any:
        return struct.unpack(fmt, self.read(struct.calcsize(fmt)))[0]

    def string(self, limit: int) -> str | None:
        """A length-prefixed string; None (skipped) when longer than `limit` bytes."""
        length = self.unpack("<Q")
        if length > limit:
            self.skip(length)
            return None
        return self.read(length).decode("utf-8", "replace")

    def value(self, kind: int, depth: int = 0) -> Any:
        """One value of type `kind`; arrays are skipped and read as None."""
        if kind in _SCALARS:
            return self.unpack(_SCALARS[kind])
        if kind == _STRING:
            return self.string(MAX_VALUE_BYTES)
        if kind == _ARRAY and depth < 4:
            item, count = self.unpack("<I"), self.unpack("<Q")
            if item in _SCALARS:
                self.skip(count * struct.calcsize(_SCALARS[item]))
            elif item == _STRING:
                self.need(count * 8)
                for _ in range(count):
                    self.skip(self.unpack("<Q"))
            else:
                self.need(count)
                for _ in range(count):
                    self.value(item, depth + 1)
            return None
        raise GGUFError(f"{self.where}: unknown GGUF value type {kind}")


def read_metadata(path: str | Path, keys: Collection[str] | None = None) -> dict[str, Any]:
    """The scalar metadata of the GGUF file at `path`.

    Parameters
    ----------
    path
        The file.
    keys
        Stop reading once these keys are found (None: read every entry).

    Raises
    ------
    GGUFError
        When the file is not a GGUF file of version 2 or 3, or its header is corrupt.
    """
    where = Path(path)
    try:
        with where.open("rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            reader = _Reader(handle, size, where)
            if handle.read(4) != MAGIC:
                raise GGUFError(f"{where} is not a GGUF file")
            version = reader.unpack("<I")
            if version not in (2, 3):
                raise GGUFError(f"{where}: GGUF version {version} is not supported (2 or 3 expected)")
            reader.unpack("<Q")  # tensor count
            count = reader.unpack("<Q")
            if count > MAX_KEYS:
                raise GGUFError(f"{where}: the GGUF header claims {count} metadata entries")
            wanted = set(keys) if keys is not None else None
            found: dict[str, Any] = {}
            for _ in range(count):
                key = reader.string(MAX_KEY_BYTES)
                if key is None:
                    raise GGUFError(f"{where}: a GGUF metadata key is longer than {MAX_KEY_BYTES} bytes")
                value = reader.value(reader.unpack("<I"))
                if value is not None:
                    found[key] = value
                if wanted is not None and wanted <= found.keys():
                    break
            return found
    except OSError as exc:
        raise GGUFError(f"cannot read {where}: {exc.strerror or exc}") from None


def describe(path: str | Path) -> tuple[str, str | None]:
    """``(kind, architecture)`` of a GGUF file: kind ``"adapter"`` for a LoRA adapter, else ``"model"``."""
    meta = read_metadata(path, ("general.type", "general.architecture", "adapter.type"))
    architecture = meta.get("general.architecture")
    architecture = architecture if isinstance(architecture, str) else None
    is_adapter = meta.get("general.type") == "adapter" or "adapter.type" in meta
    if is_adapter and meta.get("adapter.type", "lora") != "lora":
        raise GGUFError(f"{path}: adapter type {meta.get('adapter.type')!r} is not a LoRA adapter")
    return ("adapter" if is_adapter else "model"), architecture
