"""The README's results table, generated from the shipped provenance files.

Each shipped adapter's ``models/NAME.provenance.json`` keeps, under ``controleval``, the
scores its runs measured (written by ``controlagent finetune eval --record`` or recorded
with the run's command): per run the task set, the number of rows and the ASR per type
and ``overall``. This script reads those files, in the order of ``models/registry.toml``,
and prints one Markdown table of the overall ASR (%): a row per adapter and per bare base
model measured beside one, a column per task set. Nothing in the table is typed by hand;
``tests/test_docs.py`` checks that the README holds exactly this output.

Which runs count: a run named ``base`` is the bare base model (``--adapter none``); a run
named after a rule method (``expert``, ``stepwise``, ``hand-rule``, ``pidtune``) is a
reference and is left out (the rules have changed since; their current scores are in
docs/models.md); a run named ``vN-...`` is another round measured beside this one and is
left out; every other run is the adapter itself.

Run: ``python bench/results_table.py`` (prints the table), or
``python bench/results_table.py --readme README.md`` (rewrites the table between its markers).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tomllib
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
START, END = "<!-- results-table:start -->", "<!-- results-table:end -->"
#: Runs of these names are references (rule methods), not the adapter.
REFERENCES = frozenset({"expert", "stepwise", "hand-rule", "pidtune"})
#: Task sets, as (task source, rows) of a run, and their column headers, in column order.
COLUMNS: dict[tuple[str, int], str] = {
    ("builtin:engineering", 45): "engineering suite (45 plants)",
    ("builtin:data", 20): "builtin, first 2 per type (20)",
    ("builtin:data", 50): "builtin, first 5 per type (50)",
    ("builtin:data", 100): "builtin, first 10 per type (100)",
    ("builtin:data", 500): "builtin, all (500)",
}


def registry(models: Path = MODELS) -> dict[str, Any]:
    """The shipped registry (``models/registry.toml``)."""
    return tomllib.loads((models / "registry.toml").read_text("utf-8"))


def provenance(name: str, models: Path = MODELS) -> dict[str, Any] | None:
    """The provenance record shipped beside adapter ``name``, or None."""
    path = models / f"{name}.provenance.json"
    return json.loads(path.read_text("utf-8")) if path.is_file() else None


def protocol_of(record: dict[str, Any]) -> str:
    """The protocol an adapter was trained for; a record from before protocols were recorded is ``assisted``."""
    protocols = record.get("protocols") or ["assisted"]
    return str(protocols[0])


def rows(models: Path = MODELS) -> list[tuple[str, str, dict[str, float]]]:
    """(label, protocol, {column: overall ASR %}) per adapter and bare base, paper protocol first."""
    reg = registry(models)
    defaults = {reg.get("paper_adapter"): "paper default", reg.get("default_adapter"): "assisted default"}
    adapters, bases = [], {}
    for name, entry in reg.get("models", {}).items():
        record = provenance(name, models) if entry.get("kind") == "adapter" else None
        if record is None:
            continue
        protocol = protocol_of(record)
        own: dict[str, float] = {}
        for measurement in record.get("controleval", {}).values():
            for run, scores in measurement.get("runs", {}).items():
                column = COLUMNS.get((scores.get("tasks"), scores.get("rows")))
                if column is None or run in REFERENCES or re.match(r"v\d+-", run):
                    continue
                target = bases.setdefault((record["base"], protocol), {}) if run == "base" else own
                if column in target:
                    raise ValueError(f"{name}: two runs for {column!r} ({run})")
                target[column] = float(scores["asr"]["overall"])
        note = f" ({defaults[name]})" if name in defaults else ""
        adapters.append((f"`{name}`{note}", protocol, own))
    out = adapters + [(f"bare `{base}` (`--adapter none`)", protocol, cells) for (base, protocol), cells in bases.items()]
    return sorted(out, key=lambda r: r[1] != "paper")


def table(models: Path = MODELS) -> str:
    """The Markdown table: overall ASR % per model and task set, ``-`` where none was recorded."""
    found = rows(models)
    columns = [c for c in COLUMNS.values() if any(c in cells for _, _, cells in found)]
    lines = ["| model | protocol | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
    for label, protocol, cells in found:
        values = [f"{cells[c]:.1f}" if c in cells else "-" for c in columns]
        lines.append(f"| {label} | {protocol} | " + " | ".join(values) + " |")
    return "\n".join(lines)


def readme_table(text: str) -> str:
    """The table a README holds between the markers."""
    return text[text.index(START) + len(START):text.index(END)].strip("\n")


def main(argv: list[str] | None = None) -> int:
    """Print the table, or write it into a README between the markers."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", type=Path, help="rewrite the table between the markers of this file")
    args = parser.parse_args(argv)
    text = table()
    if args.readme is None:
        print(text)
        return 0
    readme = args.readme.read_text("utf-8")
    head, tail = readme[:readme.index(START) + len(START)], readme[readme.index(END):]
    args.readme.write_text(f"{head}\n{text}\n{tail}", "utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
