"""Trace files read strictly for training, and answers checked against what was measured.

``finetune data`` trusts nothing in a trace it can check. :func:`read_records` reads a
trace file and raises :class:`TraceDefect` naming the file and line of the first record
that is not one this kit writes (not JSON, no ``kind``, a field of the wrong type); the
dataset build then skips that trace with a warning, or stops with ``--strict``.
:func:`unconfirmed` says why an iteration's answer is no training target although the
trace keeps it: its text, parsed again, does not give the knobs the trace says were
measured, or those knobs do not give the controller the trace measured (an answer edited
after the run).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from controlagent.errors import ControlAgentError
from controlagent.finetune.errors import FinetuneError
from controlagent.arguments import finite_number

if TYPE_CHECKING:
    from controlagent.control.plant import Plant

#: The record kinds of trace schema version 1 (:mod:`controlagent.outputs.trace_file`).
KINDS = ("task", "route", "iteration", "resample", "final")
TRACE_VERSION = 1
#: Relative tolerance of a recomputed controller coefficient against the traced one.
COEFF_TOLERANCE = 1e-6


class TraceDefect(FinetuneError):
    """A trace file holding a record this kit does not write (the message names file and line)."""


def _defect(record: dict[str, Any]) -> str | None:
    """Why ``record`` is not a record of the trace schema (None when it is)."""
    if record.get("trace_version") != TRACE_VERSION:
        return f"trace_version {json.dumps(record.get('trace_version'))[:20]}, not {TRACE_VERSION}"
    kind = record.get("kind")
    if kind not in KINDS:
        return "no 'kind'" if kind is None else f"unknown kind {json.dumps(kind)[:40]}"
    if kind == "iteration":
        messages = record.get("messages")
        if not isinstance(messages, list) or not all(
                isinstance(m, dict) and isinstance(m.get("role"), str) and isinstance(m.get("content"), str)
                for m in messages):
            return "'messages' is not a list of {role, content} strings"
        for name, types in (("raw_answer", (str,)), ("error", (str,)), ("metrics", (dict,)),
                            ("parameter", (list,)), ("controller", (dict,)), ("teach", (bool,))):
            if record.get(name) is not None and not isinstance(record[name], types):
                return f"{name!r} is a {type(record[name]).__name__}"
        for name in ("agent", "iteration"):
            value = record.get(name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                return f"{name!r} is not a whole number"
    if kind == "final" and record.get("controller") is not None and not isinstance(record["controller"], dict):
        return "'controller' is not an object"
    return None


def read_records(path: Path) -> list[dict[str, Any]]:
    """The records of one trace file; a torn last line (a run killed mid-write) is left out.

    Raises :class:`TraceDefect` (``FILE:LINE: why``) at the first line that is not a record.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise TraceDefect(f"{path}: cannot read it ({exc.strerror or exc})") from None
    lines = data.split(b"\n")
    records = []
    for number, line in enumerate(lines[:-1], start=1):  # the last piece is "" or a torn line
        if not line.strip():
            continue
        try:
            record = json.loads(line.decode("utf-8"))
        except UnicodeDecodeError:
            raise TraceDefect(f"{path}:{number}: not UTF-8 text") from None
        except (ValueError, RecursionError) as exc:
            raise TraceDefect(f"{path}:{number}: not a JSON record ({getattr(exc, 'msg', exc)})") from None
        why = _defect(record) if isinstance(record, dict) else f"a JSON {type(record).__name__}, not an object"
        if why is not None:
            raise TraceDefect(f"{path}:{number}: {why}")
        records.append(record)
    return records


def _close(a: Sequence[Any], b: Sequence[Any], rel: float) -> bool:
    return len(a) == len(b) and all(finite_number(x) and finite_number(y) and math.isclose(x, y, rel_tol=rel, abs_tol=1e-12)
                                    for x, y in zip(a, b))


def unconfirmed(record: dict[str, Any], plant: Plant | None) -> str | None:
    """Why an iteration's answer is not confirmed by the design the trace measured, or None.

    The answer text is parsed again (the trace's ``parsed`` is not trusted); its knobs must
    be the traced ``parameter`` and, built on the task's ``plant``, give the traced
    ``controller``. A coefficient answer (no knobs) must state the traced controller.
    """
    from controlagent.agents.loop import knob_values
    from controlagent.agents.specs import AGENTS
    from controlagent.llm.schema import parse_answer
    from controlagent.control.loopshape import Controller, loop_shaping

    parsed, error = parse_answer(record.get("raw_answer") or "")
    if error is not None or not isinstance(parsed, dict):
        return "its answer text is not a JSON object"
    traced, measured = record.get("parameter"), record.get("controller")
    if not isinstance(measured, dict) or not isinstance(measured.get("num"), list) or \
            not isinstance(measured.get("den"), list):
        return "the trace holds no measured controller for it"
    if not traced:  # an answer in coefficients, read as the loop read it (leading zeros trimmed)
        try:
            stated = Controller.from_coeffs(parsed.get("num") or [], parsed.get("den") or []).to_dict()
        except (ControlAgentError, ValueError, TypeError, ArithmeticError):
            return "its coefficients give no controller"
        ok = _close(stated["num"], measured["num"], COEFF_TOLERANCE) and \
            _close(stated["den"], measured["den"], COEFF_TOLERANCE)
        return None if ok else "its coefficients are not the controller the trace measured"
    spec = AGENTS.get(record.get("agent")) if isinstance(record.get("agent"), int) else None
    knobs = knob_values(parsed, spec) if spec is not None else None
    if knobs is None or not _close(knobs, traced, 1e-9):
        return "its knobs are not the ones the trace measured"
    if plant is None:
        return "the trace states no plant to rebuild its controller on"
    try:
        built = loop_shaping(plant, *knobs).to_dict()
    except (ControlAgentError, ValueError, TypeError, ArithmeticError):
        return "its knobs give no controller"
    if not (_close(built["num"], measured["num"], COEFF_TOLERANCE)
            and _close(built["den"], measured["den"], COEFF_TOLERANCE)):
        return "its knobs do not give the controller the trace measured"
    return None
