"""A short ControlEval pass with the real embedded model, then its report."""

import json
import time

import pytest
from typer.testing import CliRunner

from controleval.cli import eval_app
from controleval.generate import generate
from controleval.tasks import save_tasks
from llm_fixtures import needs_llama_cpp

runner = CliRunner()
TYPES = "first_order_stable_fast,first_order_unstable"


@pytest.mark.llm
def test_controlagent_with_the_embedded_model_runs_and_reports(llm_dirs, tmp_path):
    needs_llama_cpp()
    save_tasks(generate(0, n=1), tmp_path / "tasks")
    out = tmp_path / "run"
    start = time.monotonic()
    res = runner.invoke(eval_app, ["run", "--tasks", str(tmp_path / "tasks"), "--method", "controlagent",
                                   "--types", TYPES, "--limit", "1", "--max-iter", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert time.monotonic() - start < 60
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["type"] for r in rows) == sorted(TYPES.split(","))
    assert all(1 <= r["iterations"] <= 2 and r["tokens"]["prompt"] > 100 for r in rows)
    assert all(r["success"] for r in rows), [r["reason"] for r in rows]  # the shipped agent solves both
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["backend"] == "llamacpp" and manifest["model"] == "smollm2-135m-instruct"
    assert manifest["adapter"] == "controlagent-smollm2-135m" and manifest["options"]["compact"]
    assert len(manifest["files"]["model"]["sha256"]) == 64
    res = runner.invoke(eval_app, ["report", str(out)])
    assert res.exit_code == 0, res.output
    text = (out / "report.md").read_text()
    assert "| run: controlagent (smollm2-135m-instruct+controlagent-smollm2-135m) [assisted] |" in text
    assert "paper: ControlAgent" not in text and "left out" in text  # the paper's rows stand beside paper runs only
    assert (out / "report_run_errors.png").stat().st_size > 10_000
    assert (out / "report_run_budget.png").stat().st_size > 10_000
