"""ControlEval tasks and the ten-file JSON layout of the authors' release (``docs/controleval.md``).

A directory holds up to ten files, one per task type, named ``<type>_data.json``; each is
a JSON list of objects::

    {"id": 0, "num": [4.2], "den": [1, 0.8], "phase_margin_min": 61.3,
     "settling_time_min": 0.0012, "settling_time_max": 1.7, "steadystate_error_max": 0.0001,
     "gain_margin_min": 7.1, "overshoot_max": 12.0, "metadata": "...", "scenario": "fast"}

The delay file adds ``"tau"`` (seconds). :func:`load_tasks` and :func:`save_tasks` read and
write exactly this layout, so a user can run on the authors' files and they on ours. A
``"witness"`` key (the knobs of a design proven to meet the task) is written only when a
task carries one; readers of the original layout ignore it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

from controlagent.errors import ControlAgentError
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements
from controlagent.arguments import finite_number

log = logging.getLogger(__name__)

#: The ten task types in the order of the paper's tables (file stems without ``_data``).
TASK_TYPES: tuple[str, ...] = (
    "first_order_stable_fast",
    "first_order_stable_moderate",
    "first_order_stable_slow",
    "second_order_stable_fast",
    "second_order_stable_moderate",
    "second_order_stable_slow",
    "first_order_unstable",
    "second_order_unstable",
    "first_order_w_delay",
    "higher_order",
)

#: The engineering suite's families (:mod:`controleval.engineering`), task types of their own.
ENGINEERING_TYPES: tuple[str, ...] = (
    "integrator", "double_integrator", "integrator_lags", "unstable", "nonminimum_phase",
    "resonance", "delay_lag", "delay_two_lags", "time_scale",
)

#: The tuning benchmark's families (:mod:`controleval.tuning`), task types of their own.
TUNING_TYPES: tuple[str, ...] = (
    "lag_chain", "lag_chain_delay", "fopdt", "sopdt", "integrating", "nmp_chain", "four_lags",
    "lag_resonance", "conditionally_stable",
)

#: Every task type a task set may hold: ControlEval's ten, the suite's families, the benchmark's.
ALL_TYPES: tuple[str, ...] = TASK_TYPES + ENGINEERING_TYPES + TUNING_TYPES

#: Task types whose plants carry a delay (their files hold a ``tau`` key).
DELAY_TYPES = frozenset({"first_order_w_delay"})

SCENARIOS = ("fast", "moderate", "slow", "other")

_REQUIRED = ("id", "num", "den", "phase_margin_min", "settling_time_min", "settling_time_max",
             "steadystate_error_max")
_OPTIONAL_NUMBERS = ("gain_margin_min", "overshoot_max")


class TaskFileError(ControlAgentError):
    """A ControlEval file is missing, unreadable or holds a malformed entry."""


@dataclass(frozen=True)
class Task:
    """One ControlEval task: a plant, its requirements and where it came from.

    ``requirements`` holds what the main results table checks (phase margin, settling
    window, steady-state error). The gain-margin and overshoot limits every task also
    carries are kept apart, because only the gain-margin table uses them; see
    :meth:`requirements_with_gain_margin`.
    """

    type: str
    id: int
    plant: Plant
    requirements: Requirements
    gain_margin_min: float | None = None
    overshoot_max: float | None = None
    metadata: str = ""
    scenario: str = "other"
    witness: tuple[float, ...] | None = None

    @property
    def agent(self) -> int:
        """The task-specific agent (1-6) the plant belongs to."""
        return self.plant.agent

    def requirements_with_gain_margin(self) -> Requirements:
        """The main requirements plus ``gain_margin_min`` (the paper's gain-margin table)."""
        return replace(self.requirements, gain_margin_min=self.gain_margin_min)

    def to_json(self) -> dict[str, Any]:
        """The entry as the authors' layout writes it (``tau`` only for delayed plants)."""
        req = self.requirements
        out: dict[str, Any] = {"id": self.id, "num": list(self.plant.num), "den": list(self.plant.den)}
        if self.type in DELAY_TYPES or self.plant.delay > 0:
            out["tau"] = self.plant.delay
        out.update({
            "phase_margin_min": req.phase_margin_min,
            "settling_time_min": req.settling_time_min,
            "settling_time_max": req.settling_time_max,
            "steadystate_error_max": req.steadystate_error_max,
            "gain_margin_min": self.gain_margin_min,
            "overshoot_max": self.overshoot_max,
            "metadata": self.metadata,
            "scenario": self.scenario,
        })
        if self.witness is not None:
            out["witness"] = list(self.witness)
        return out


def content_key(plant: Mapping[str, Any], requirements: Mapping[str, Any]) -> str:
    """A task's identity from what it asks (plant and requirements, 6 digits), never its name.

    Two tasks with the same key pose the same design problem, whatever file or type they
    came from; the fine-tuning data uses it to keep evaluation tasks out of training.

    >>> req = {"phase_margin_min": 60, "settling_time_min": 0.5, "settling_time_max": 3}
    >>> a = content_key({"num": [1], "den": [1, 2], "delay": 0}, req)
    >>> a == content_key({"num": [1.0], "den": [1.0, 2.0], "delay": 0.0}, {**req, "phase_margin_min": 60.0})
    True
    >>> a == content_key({"num": [1], "den": [1, 2.5], "delay": 0}, req), len(a)
    (False, 64)
    """
    def six(values: Any) -> list[str]:
        return [f"{float(v):.6g}" for v in values]

    ident = {"num": six(plant.get("num") or []), "den": six(plant.get("den") or []),
             "delay": six([plant.get("delay") or 0.0]),
             "req": six(requirements.get(k) or 0.0 for k in ("phase_margin_min", "settling_time_min",
                                                                  "settling_time_max"))}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def task_key(task: Task) -> str:
    """:func:`content_key` of a task."""
    return content_key(task.plant.to_dict(), task.requirements.to_dict())


def task_file(directory: str | os.PathLike[str], task_type: str) -> Path:
    """Path of one type's file in a ControlEval directory."""
    return Path(directory) / f"{task_type}_data.json"


def default_scenario(task_type: str) -> str:
    """The scenario a type's name implies (``fast``/``moderate``/``slow``, else ``other``)."""
    tail = task_type.rsplit("_", 1)[-1]
    return tail if tail in SCENARIOS[:3] else "other"


def _number(entry: Mapping[str, Any], key: str, where: str, optional: bool = False) -> float | None:
    value = entry.get(key)
    if value is None and optional:
        return None
    if not finite_number(value):
        raise TaskFileError(f"{where}: {key!r} must be a finite number, got {value!r}")
    return float(value)


def task_from_json(entry: Any, task_type: str, where: str) -> Task:
    """Build a :class:`Task` from one list entry; ``where`` names file and index in errors."""
    if not isinstance(entry, dict):
        raise TaskFileError(f"{where}: an entry must be a JSON object, got {type(entry).__name__}")
    missing = [k for k in _REQUIRED if k not in entry]
    if task_type in DELAY_TYPES and "tau" not in entry:
        missing.append("tau")
    if missing:
        raise TaskFileError(f"{where}: missing key(s) {', '.join(missing)}")
    tid = entry["id"]
    if isinstance(tid, bool) or not isinstance(tid, int):
        raise TaskFileError(f"{where}: 'id' must be an integer, got {tid!r}")
    for key in ("num", "den"):
        if not isinstance(entry[key], list):
            raise TaskFileError(f"{where}: {key!r} must be a list of numbers, got {entry[key]!r}")
    delay = _number(entry, "tau", where, optional=True) or 0.0
    sse = _number(entry, "steadystate_error_max", where, optional=True)
    try:
        plant = Plant.from_coeffs(entry["num"], entry["den"], delay)
        req = Requirements(phase_margin_min=_number(entry, "phase_margin_min", where),
                           settling_time_min=_number(entry, "settling_time_min", where),
                           settling_time_max=_number(entry, "settling_time_max", where),
                           steadystate_error_max=sse)
    except TaskFileError:
        raise
    except ControlAgentError as exc:
        raise TaskFileError(f"{where}: {exc}") from None
    extra = {k: _number(entry, k, where, optional=True) for k in _OPTIONAL_NUMBERS}
    metadata = entry.get("metadata", "")
    if not isinstance(metadata, str):
        raise TaskFileError(f"{where}: 'metadata' must be text, got {metadata!r}")
    scenario = entry.get("scenario", default_scenario(task_type))
    if scenario not in SCENARIOS:
        raise TaskFileError(f"{where}: 'scenario' must be one of {', '.join(SCENARIOS)}, got {scenario!r}")
    witness = entry.get("witness")
    if witness is not None:
        if not isinstance(witness, list) or not all(
                finite_number(v) for v in witness):
            raise TaskFileError(f"{where}: 'witness' must be a list of finite numbers, got {witness!r}")
        witness = tuple(float(v) for v in witness)
    return Task(task_type, tid, plant, req, extra["gain_margin_min"], extra["overshoot_max"],
                metadata, scenario, witness)


def load_task_file(path: str | os.PathLike[str], task_type: str | None = None) -> list[Task]:
    """Read one ``<type>_data.json`` file; the type defaults to the file name's stem."""
    path = Path(path)
    if task_type is None:
        task_type = path.name.removesuffix(".json").removesuffix("_data")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise TaskFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TaskFileError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, list):
        raise TaskFileError(f"{path}: the file must hold a JSON list of tasks, got {type(data).__name__}")
    tasks, seen = [], {}
    for i, entry in enumerate(data):
        where = f"{path} [index {i}]"
        task = task_from_json(entry, task_type, where)
        if task.id in seen:
            raise TaskFileError(f"{where}: id {task.id} already used at index {seen[task.id]}")
        seen[task.id] = i
        tasks.append(task)
    return tasks


def load_shipped(folder: str, types: Sequence[str]) -> dict[str, list[Task]]:
    """A task set that ships in ``controleval/data/FOLDER/`` (the engineering suite, the tuning set)."""
    from importlib import resources

    data = resources.files("controleval").joinpath("data", folder)
    with resources.as_file(data) as path:
        return load_tasks(path, types)


def load_tasks(directory: str | os.PathLike[str], types: Sequence[str] = TASK_TYPES) -> dict[str, list[Task]]:
    """Load every present ``<type>_data.json`` of a ControlEval directory.

    Missing files are skipped (a log line names what was found and what was not); a
    directory with none of them is an error that lists the expected names.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise TaskFileError(f"{directory}: not a directory")
    found = [t for t in types if task_file(directory, t).is_file()]
    if not found:
        names = ", ".join(task_file(directory, t).name for t in types)
        raise TaskFileError(f"{directory}: no ControlEval files found (expected any of {names})")
    missing = [t for t in types if t not in found]
    if missing:
        log.info("loaded %d of %d task types from %s: found %s; missing %s", len(found), len(types),
                 directory, ", ".join(found), ", ".join(missing))
    return {t: load_task_file(task_file(directory, t), t) for t in found}


def dumps_tasks(tasks: Sequence[Task]) -> str:
    """The JSON text of one type's file (stable: fixed key order, two-space indent)."""
    return json.dumps([t.to_json() for t in tasks], indent=2, allow_nan=False) + "\n"


def save_tasks(tasks: Mapping[str, Sequence[Task]], directory: str | os.PathLike[str]) -> list[Path]:
    """Write one ``<type>_data.json`` per key of ``tasks``; returns the paths written.

    Every task must belong to the file it is written to, so a mix-up cannot silently
    produce a file the loader would read back differently.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for task_type, items in tasks.items():
        wrong = [t.id for t in items if t.type != task_type]
        if wrong:
            raise TaskFileError(f"tasks {wrong[:5]} have another type than the file {task_type!r}")
        path = task_file(directory, task_type)
        path.write_text(dumps_tasks(items), encoding="utf-8")
        written.append(path)
    return written


def write_suite(argv: list[str] | None, description: str, build: Any, default_seed: int, seed_help: str) -> None:
    """The ``--out DIR [--seed N] [--quiet]`` command that writes a generated suite's task files.

    ``build(seed, progress)`` returns the tasks by family; progress lines go to stderr unless ``--quiet``.
    """
    import argparse
    import sys

    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", required=True, help="directory for the <family>_data.json files")
    ap.add_argument("--seed", type=int, default=default_seed, help=f"{seed_help} (default {default_seed})")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = ap.parse_args(argv)
    tasks = build(args.seed, None if args.quiet else sys.stderr)
    save_tasks(tasks, args.out)
    print(f"wrote {sum(map(len, tasks.values()))} tasks in {len(tasks)} families to {args.out}")
