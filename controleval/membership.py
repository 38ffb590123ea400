"""Which rows of a run directory its manifest asked for, so a report counts only those.

A run's manifest records the task ids of every invocation (``task_ids``, by type) and
each invocation's trial count (``commands[].trials``). A row of another type or id, or
of a trial no invocation asked for (appended by hand, copied from another run), is left
out of every report and named in a warning, so it cannot change a score unseen. Runs
begun before ids were recorded are checked by type (``task_counts``) and trial only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from controleval.methods import Row

#: Rows named one by one in a warning; the rest are counted.
SHOWN = 5


def merged_ids(old: Any, new: Mapping[str, Sequence[int]]) -> dict[str, list[int]] | None:
    """The task ids of every invocation of a run, by type (``task_ids`` of its manifest).

    ``old`` is the recorded value; None (a run begun before ids were recorded) gives None,
    since which ids its earlier invocations asked for is unknown.

    >>> merged_ids({"a": [0, 1]}, {"a": [1, 2], "b": [0]})
    {'a': [0, 1, 2], 'b': [0]}
    >>> merged_ids(None, {"a": [0]}) is None
    True
    """
    if not isinstance(old, dict):
        return None
    out: dict[str, list[int]] = {}
    for ids in (old, new):
        for t, values in ids.items():
            if isinstance(values, list):
                out[t] = sorted({*out.get(t, []), *(v for v in values if isinstance(v, int))})
    return out


def _trials(manifest: Mapping[str, Any]) -> int | None:
    """The most trials any invocation asked for (None when the manifest does not say)."""
    asked = [c.get("trials") for c in manifest.get("commands") or [] if isinstance(c, dict)]
    counts = [n for n in asked if isinstance(n, int) and not isinstance(n, bool)]
    return max(counts) if counts and len(counts) == len(asked) else None


def stray(manifest: Mapping[str, Any], row: Row) -> str | None:
    """Why ``row`` is not one the run asked for (None when it is).

    >>> from controleval.methods import Row
    >>> m = {"task_ids": {"integrator": [0, 1]}, "commands": [{"trials": 1}]}
    >>> row = dict(type="integrator", id=7, trial=0, method="expert", agent=1, success=True, success_gm=True,
    ...            iterations=1, parameters=None, controller=None, metrics=None, verdicts=None, reason="")
    >>> stray(m, Row(**row)), stray(m, Row(**{**row, "id": 1, "trial": 1}))
    ('task id 7 of integrator is not in the manifest', 'trial 1 was never asked for (the run has 1 trial(s))')
    """
    ids = manifest.get("task_ids")
    counts = manifest.get("task_counts")
    if isinstance(ids, dict):
        if row.type not in ids:
            return f"type {row.type} is not in the manifest"
        if row.id not in ids[row.type]:
            return f"task id {row.id} of {row.type} is not in the manifest"
    elif isinstance(counts, dict) and row.type not in counts:
        return f"type {row.type} is not in the manifest"
    trials = _trials(manifest)
    if trials is not None and not 0 <= row.trial < trials:
        return f"trial {row.trial} was never asked for (the run has {trials} trial(s))"
    return None


def split_rows(manifest: Mapping[str, Any], rows: Sequence[Row]) -> tuple[list[Row], list[str]]:
    """(the rows the run asked for, one note per row left out: ``type/id trial N: why``)."""
    kept, notes = [], []
    for row in rows:
        why = stray(manifest, row)
        if why is None:
            kept.append(row)
        else:
            notes.append(f"{row.type}/{row.id} trial {row.trial}: {why}")
    return kept, notes


def warning(where: str, notes: Sequence[str]) -> str:
    """One line naming the rows left out of ``where`` (the first :data:`SHOWN`, then a count)."""
    shown = "; ".join(notes[:SHOWN]) + (f"; and {len(notes) - SHOWN} more" if len(notes) > SHOWN else "")
    return f"{where}: {len(notes)} row(s) its manifest did not ask for are left out ({shown})"
