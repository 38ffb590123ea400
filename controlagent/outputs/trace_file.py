"""Design traces: one JSON line per iteration plus a final record (schema version 1).

Every record carries ``"trace_version": 1`` and ``"kind"``:

* ``"task"`` (benchmark runs, first record): ``type``, ``id``, ``trial``, ``method``,
  ``plant``, ``requirements``, ``gain_margin_min``, ``overshoot_max``.
* ``"route"``: ``task``, ``plant``, ``requirements``, ``computed_agent``, ``llm_agent``,
  ``agent`` (the one used), ``summary``, ``analysis``, ``backend``, ``model``.
* ``"iteration"``: ``task``, ``agent``, ``backend``, ``model``, ``adapter``, ``iteration``
  (1-based), ``messages`` (the exact chat sent), ``raw_answer``, ``parsed``,
  ``parameter``, ``controller`` ({num, den} or null), ``metrics`` (as ``evaluate
  --json``, or null), ``verdicts``, ``success``, ``feedback`` (the failure sentences the
  next prompt carries), ``error``, ``tokens`` ({prompt, completion}), ``seconds``,
  ``teach`` (false for a teacher's deliberately wrong start, which is never trained on;
  added within version 1, so a missing field reads as true).
* ``"resample"``: ``task``, ``iteration``, ``repeats`` (the memory line an answer
  repeated, or null), ``slips`` (the wrong steps of its ``design``), ``brackets`` (the
  brackets it wrote that the measured designs contradict), ``bounds`` (its knobs outside
  their bounds), ``mismatches`` (its knobs that its written steps do not give),
  ``ungrounded`` (operands of its steps that come from nowhere), ``wrong_way`` (its
  crossover moved against the last measured design's verdict), ``raw_answer``,
  ``tokens``: a model call whose answer repeated a measured design or, in the paper
  protocol, failed one of those checks, so it was asked again (same prompt, another
  seed) instead of being measured. ``slips``, ``brackets``, ``bounds``, ``mismatches``,
  ``ungrounded`` and ``wrong_way`` were added within version 1, so a missing field reads as none.
* ``"final"``: ``task``, ``agent``, ``success``, ``iterations``, ``resamples``, ``parameter``,
  ``controller``, ``metrics``, ``verdicts``, ``reason``, ``tokens``, ``seconds``.

Traces never hold secrets: API keys live in environment variables that no record reads.
The reader skips a half-written last line (a run killed mid-write).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator

from controlagent.outputs.files import open_append

TRACE_VERSION = 1


class TraceWriter:
    """Append trace records to a JSONL file, one flushed line each."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open_append(self.path)

    def write(self, kind: str, **fields: Any) -> None:
        record = {"trace_version": TRACE_VERSION, "kind": kind, **fields}
        self._fh.write(json.dumps(record, allow_nan=False, default=_jsonable) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> "TraceWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _jsonable(x: Any) -> Any:
    if hasattr(x, "to_dict"):
        return x.to_dict()
    if isinstance(x, complex):
        return [x.real, x.imag]
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def read_trace(path: str | Path) -> Iterator[dict[str, Any]]:
    """Yield the complete records of a trace file, skipping a torn final line."""
    with Path(path).open(encoding="utf-8") as fh:
        for line in fh:
            if not line.endswith("\n"):
                return
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if record.get("trace_version") == TRACE_VERSION:
                yield record
