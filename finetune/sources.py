"""What a dataset's traces came from, read from the manifests of their run directories.

``finetune data`` records it in ``stats.json``: the generator seeds (so no evaluation task
is trained on unseen), the protocols, and per run directory the agent and the number of
trajectories kept.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator, Sequence

from controlagent.protocols import DEFAULT


def _manifests(run_dirs: Sequence[str | Path]) -> Iterator[dict[str, Any]]:
    """The readable manifests of these run directories (and of their subfolders); others are passed over."""
    for d in run_dirs:
        for manifest in [Path(d) / "manifest.json", *Path(d).glob("*/manifest.json")] if Path(d).is_dir() else []:
            try:
                data = json.loads(manifest.read_text("utf-8")) if manifest.is_file() else None
            except (OSError, ValueError, RecursionError):
                continue
            if isinstance(data, dict):
                yield data


def teacher_seeds(run_dirs: Sequence[str | Path]) -> list[int]:
    """Generator seeds of the task sets behind these runs (from their manifests)."""
    seeds = set()
    for m in _manifests(run_dirs):
        tasks = m.get("tasks")
        source = tasks.get("source") if isinstance(tasks, dict) else None
        if isinstance(source, str) and source.removeprefix("generated-seed-").isdigit():
            seeds.add(int(source.removeprefix("generated-seed-")))
    return sorted(seeds)


def teacher_protocols(run_dirs: Sequence[str | Path]) -> list[str]:
    """The protocols the traces behind these runs were made in (older runs: assisted)."""
    return sorted({str(m.get("protocol", DEFAULT.name)) for m in _manifests(run_dirs)})


def per_source(run_dirs: Sequence[str | Path], kept: Sequence[Any]) -> dict[str, dict[str, Any]]:
    """For each run directory given: its method, backend, model, adapter, protocol and the trajectories kept."""
    out: dict[str, dict[str, Any]] = {}
    for d in run_dirs:
        root = Path(d).resolve()
        manifests = list(_manifests([d]))
        out[str(root)] = {
            "agents": sorted({json.dumps({k: m.get(k) for k in ("method", "backend", "model", "adapter", "protocol")},
                                         sort_keys=True) for m in manifests}),
            "kept": sum(1 for t in kept if t.examples and Path(t.examples[0].source).resolve().is_relative_to(root)),
        }
    return out
