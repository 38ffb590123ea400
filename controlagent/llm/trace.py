"""Trace sinks: where a backend records each chat call (request and result)."""

from __future__ import annotations

import json
import threading
from pathlib import Path

from controlagent.llm.base import TraceRecord


class JsonlTrace:
    """Append one JSON line per chat call to a file.

    A record holds the messages, schema, sampling settings and the full result; never
    credentials, which no backend puts in a :class:`TraceRecord`.

    Parameters
    ----------
    path
        The file to append to; its folder is created when missing.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()

    def __call__(self, record: TraceRecord) -> None:
        line = json.dumps(record.to_dict(), ensure_ascii=False, default=str)
        with self._lock:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("a", encoding="utf-8") as handle:
                handle.write(line + "\n")

    def __repr__(self) -> str:
        return f"JsonlTrace({str(self.path)!r})"


class MemoryTrace(list):
    """Keep trace records in memory (a list), for tests and interactive use."""

    def __call__(self, record: TraceRecord) -> None:
        self.append(record)
