"""`controlagent design` end to end: the real embedded model, and the expert engineer."""

import json

import pytest
from typer.testing import CliRunner

from controlagent.control.evaluator import measure
from controlagent.cli.app import app
from controlagent.control.loopshape import Controller
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements, assess
from controlagent.outputs.trace_file import read_trace

runner = CliRunner()
DEMO = ["19.95/(s+0.3897)", "--pm", "71.54", "--ts", "0.005:3.726"]


def check_outputs_agree(out, payload):
    records = list(read_trace(out / "trace.jsonl"))
    kinds = [r["kind"] for r in records]
    assert kinds[0] == "route" and kinds[-1] == "final" and kinds.count("iteration") == payload["iterations"]
    final = records[-1]
    assert final["success"] == payload["success"] and final["controller"] == payload["controller"]
    report = (out / "report.md").read_text()
    assert f"after {payload['iterations']} iteration(s)" in report
    if payload["controller"]:
        assert (out / "bode.png").stat().st_size > 10_000 and (out / "step.png").stat().st_size > 10_000
        assert "![bode](bode.png)" in report
        iters = [r for r in records if r["kind"] == "iteration" and r["controller"] == payload["controller"]]
        assert iters and iters[0]["metrics"]["phase_margin"] == payload["metrics"]["phase_margin"]
    return records


def run_design_json(out, *extra):
    """``controlagent design`` on the demo plant with ``--json``: its exit code checked, its payload."""
    res = runner.invoke(app, ["design", *DEMO, *extra, "--out", str(out), "--json"])
    assert res.exit_code in (0, 1), res.output
    return json.loads(res.stdout[res.stdout.index("{"):])


@pytest.mark.llm
def test_design_with_the_real_embedded_model(tmp_path):
    out = tmp_path / "run"
    payload = run_design_json(out, "--max-iter", "2")
    assert payload["agent"] == 1 and payload["iterations"] <= 2
    assert set(payload) >= {"success", "agent", "iterations", "parameters", "controller", "metrics", "trace"}
    records = check_outputs_agree(out, payload)
    first = next(r for r in records if r["kind"] == "iteration")
    assert first["backend"] == "llamacpp" and first["model"] == "smollm2-135m-instruct+controlagent-smollm2-135m"
    assert first["adapter"] == "controlagent-smollm2-135m"
    assert first["messages"][0]["role"] == "system" and first["raw_answer"]
    assert "Python options:" in first["messages"][1]["content"]  # local models get the compact prompt
    assert first["tokens"]["prompt"] > 100
    assert payload["success"], payload["reason"]  # the shipped agent solves the demo plant


@pytest.mark.llm
def test_design_with_the_bare_base_model(tmp_path):
    out = tmp_path / "bare"
    res = runner.invoke(app, ["design", *DEMO, "--max-iter", "1", "--adapter", "none", "--full", "--out", str(out),
                              "--json"])
    assert res.exit_code in (0, 1), res.output
    first = next(r for r in read_trace(out / "trace.jsonl") if r["kind"] == "iteration")
    assert first["model"] == "smollm2-135m-instruct" and first["adapter"] is None
    assert "Python's candidate designs" in first["messages"][1]["content"]


def test_design_with_the_expert_solves_the_demo_plant(tmp_path):
    out = tmp_path / "expert"
    res = runner.invoke(app, ["design", *DEMO, "--sse", "1e-4", "--backend", "expert", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    payload = json.loads(res.stdout[res.stdout.index("{"):])
    assert payload["success"]
    check_outputs_agree(out, payload)
    g = parse_plant(DEMO[0])
    k = Controller.from_coeffs(payload["controller"]["num"], payload["controller"]["den"])
    assert assess(measure(g, k), Requirements(71.54, 0.005, 3.726, 1e-4)).success


@pytest.mark.parametrize("args, message", [
    (["1/(s+1)", "--pm", "45", "--ts", "3:1"], "is empty"),
    (["1/(s+1)", "--pm", "180", "--ts", "0:1"], "impossible"),
    (["1/(s+", "--pm", "45", "--ts", "0:1"], "unbalanced parenthesis at column 5"),
])
def test_design_rejects_bad_specs_before_any_model_runs(args, message, tmp_path):
    res = runner.invoke(app, ["design", *args, "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and message in res.output
    assert "loading model" not in res.output and not (tmp_path / "x").exists()


@pytest.mark.llm
def test_design_in_the_paper_protocol_runs_the_shipped_specialist(tmp_path):
    out = tmp_path / "paper"
    payload = run_design_json(out, "--protocol", "paper")
    assert payload["protocol"] == "paper" and payload["adapter"] == "controlagent-paper-smollm2-135m-v12"
    records = check_outputs_agree(out, payload)
    assert records[0]["protocol"] == "paper"
    first = next(r for r in records if r["kind"] == "iteration")
    prompt = first["messages"][1]["content"]
    assert "Poles: -0.39" in prompt and "Python options" not in prompt
    assert first["raw_answer"].startswith('{"design": "start: 12/')  # the specialist shows its arithmetic
    assert payload["success"], payload["reason"]
