"""`controlagent eval run/report/compare` end to end on small generated sets."""

import json

import pytest
from run_helpers import generated_tasks
from typer.testing import CliRunner

from controleval.cli import eval_app

runner = CliRunner()


@pytest.fixture(scope="module")
def task_dir(tmp_path_factory):
    return generated_tasks(tmp_path_factory.mktemp("tasks"), 3)


@pytest.fixture(scope="module")
def runs(task_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for method in ("expert", "pidtune"):
        res = runner.invoke(eval_app, ["run", "--tasks", str(task_dir), "--method", method, "--trials", "2",
                                       "--out", str(root / method)])
        assert res.exit_code == 0, res.output
        assert "54 row(s) run, 0 already done, 54 in all" in res.stdout
    return root


def test_run_writes_rows_manifest_and_traces(runs):
    lines = (runs / "expert" / "results.jsonl").read_text().splitlines()
    row = json.loads(lines[0])
    assert {"type", "id", "trial", "success", "success_gm", "iterations", "parameters", "controller", "metrics",
            "tokens", "seconds"} <= set(row)
    manifest = json.loads((runs / "expert" / "manifest.json").read_text())
    assert manifest["method"] == "expert" and manifest["commands"][0]["trials"] == 2
    assert "api_key" not in json.dumps(manifest).replace("api_key_env", "")
    assert len(list((runs / "expert" / "traces").glob("*.jsonl"))) == 54


def test_rerun_is_a_no_op(runs, task_dir):
    res = runner.invoke(eval_app, ["run", "--tasks", str(task_dir), "--method", "expert", "--trials", "2",
                                   "--out", str(runs / "expert"), "--quiet"])
    assert res.exit_code == 0 and "0 row(s) run, 54 already done" in res.stdout


def test_report_renders_tables_and_plots(runs, tmp_path):
    out = tmp_path / "rep" / "summary.md"
    res = runner.invoke(eval_app, ["report", str(runs / "expert"), str(runs / "pidtune"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert "| method | 1st stb fast | mod | slow | 2nd stb fast | mod | slow | 1st ustb | 2nd ustb | delay | higher " \
           "| overall |" in text
    assert "| expert: expert [assisted] |" in text and "| pidtune: pidtune [none] |" in text
    # beside runs without a paper-protocol run, only the paper's PIDtune row (our pidtune has no LLM) stands
    assert "| paper: PIDtune [paper] | 56.0 |" in text and "paper: ControlAgent" not in text
    assert "left out: none of these runs used the paper protocol" in text
    assert "## With the gain-margin requirement" in text
    pngs = sorted(p.name for p in out.parent.glob("*.png"))
    assert "## Solved by the first design (%)" in text
    assert len(pngs) == 4 and all(f"]({p})" in text for p in pngs)
    assert all((out.parent / p).stat().st_size > 10_000 for p in pngs)


def test_compare_shows_differences(runs):
    res = runner.invoke(eval_app, ["compare", str(runs / "expert"), str(runs / "pidtune")])
    assert res.exit_code == 0, res.output
    assert "| type | expert [assisted] | pidtune [none] | paper: PIDtune | Δ pidtune |" in res.stdout
    asr = res.stdout.split("## ASR (%) per task type")[1]
    overall = next(line for line in asr.splitlines() if line.startswith("| overall"))
    assert overall.split("|")[-2].strip().startswith("-")
    assert "warning" not in res.output  # same tasks, types, limit and trials
    assert (runs / "expert" / "compare.md").read_text() in res.stdout
    assert (runs / "expert" / "compare.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, message", [
    (["run", "--method", "best", "--out", "x"], "unknown method 'best'"),
    (["run", "--method", "expert", "--types", "fast", "--out", "x"], "unknown task type(s) fast"),
    (["run", "--method", "expert", "--tasks", "no/such/dir", "--out", "x"], "not a directory"),
    (["run", "--method", "pidtune", "--backend", "openai", "--out", "x"], "drop --backend"),
    (["report", "no/such/run"], "no manifest.json here"),
    (["compare", "one"], "at least two run directories"),
])
def test_clear_errors(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(eval_app, args)
    assert res.exit_code == 2 and message in res.output
    assert not (tmp_path / "x").exists()


def test_compare_warns_about_runs_that_used_other_tasks_or_limits(runs, task_dir, tmp_path):
    same = runner.invoke(eval_app, ["compare", str(runs / "expert"), str(runs / "pidtune")])
    assert "warning:" not in same.output  # pidtune has no prompt: it fits beside either protocol
    short = tmp_path / "short"
    res = runner.invoke(eval_app, ["run", "--tasks", str(task_dir), "--method", "expert", "--limit", "1",
                                   "--max-iter", "3", "--out", str(short), "--quiet"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(eval_app, ["compare", str(runs / "expert"), str(short)])
    assert res.exit_code == 0, res.output
    warnings = [line for line in res.output.splitlines() if line.startswith("warning:")]
    assert any("different limits" in w for w in warnings) and any("different iteration budgets" in w for w in warnings)
    assert any("different trial counts" in w for w in warnings)
