"""What the eval-run tests share: a folder of generated tasks, and one `controlagent eval run` read back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from controleval.generate import generate
from controleval.tasks import save_tasks


def generated_tasks(directory: Path, n: int) -> Path:
    """``directory`` holding the generator's first ``n`` tasks of each type (seed 0)."""
    save_tasks(generate(0, n=n), directory)
    return directory


def eval_rows(out: Path, *args: str) -> list[dict[str, Any]]:
    """The result rows of ``controlagent eval run ARGS --out OUT --quiet``, which must exit 0."""
    from typer.testing import CliRunner

    from controlagent.cli.app import app

    res = CliRunner().invoke(app, ["eval", "run", *args, "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
