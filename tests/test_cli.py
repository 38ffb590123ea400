"""`controlagent evaluate` end to end, as a user runs it (subprocess) and through CliRunner."""

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from controlagent.cli.app import app

runner = CliRunner()
DEMO = ["19.95/(s+0.3897)", "--omega-l", "3", "--beta-b", "3.16", "--pm", "71.54", "--ts", "0.005:3.726"]


def test_evaluate_json_has_the_documented_keys(tmp_path):
    res = runner.invoke(app, ["evaluate", *DEMO, "--sse", "1e-4", "--json", "--plot", str(tmp_path)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["success"] is True and out["agent"] == 1
    assert set(out["controller"]) >= {"num", "den"}
    assert set(out["metrics"]) >= {"stable", "phase_margin", "gain_margin", "gain_crossover", "phase_crossover",
                                   "settling_time", "overshoot", "rise_time", "steadystate_error",
                                   "closed_loop_poles"}
    assert out["verdicts"]["phase_margin"]["ok"] is True
    assert (tmp_path / "bode.png").stat().st_size > 10_000 and (tmp_path / "step.png").stat().st_size > 10_000


def test_evaluate_table_and_failure_exit_code():
    res = runner.invoke(app, ["evaluate", "19.95/(s+0.3897)", "--omega-l", "1", "--beta-b", "3.16",
                              "--pm", "45", "--ts", "0.005:0.5"])
    assert res.exit_code == 1
    assert "settling time (2%)" in res.output and "FAIL" in res.output and "FAILED:" in res.output


def test_evaluate_user_controller():
    res = runner.invoke(app, ["evaluate", "1/(s+1)", "--num", "2,2", "--den", "1,0", "--pm", "60",
                              "--ts", "0.1:3", "--json"])
    out = json.loads(res.output)
    assert out["metrics"]["phase_margin"] == pytest.approx(90.0)
    assert out["metrics"]["gain_margin"] == "inf"


@pytest.mark.parametrize("args, message", [
    (["1/(s+", "--omega-l", "1", "--beta-b", "1", "--pm", "45", "--ts", "0:1"], "unbalanced parenthesis at column 5"),
    (["1/(s+1)", "--omega-l", "1", "--beta-b", "1", "--pm", "190", "--ts", "0:1"], "impossible"),
    (["1/(s+1)", "--omega-l", "1", "--beta-b", "1", "--pm", "45", "--ts", "2:1"], "is empty"),
    (["1/(s+1)", "--pm", "45", "--ts", "0:1"], "give --omega-l and --beta-b"),
    (["1/(s+1)", "--num", "1", "--pm", "45", "--ts", "0:1"], "both --num and --den"),
    (["1/(s+1)", "--num", "1,x", "--den", "1", "--pm", "45", "--ts", "0:1"], "list of numbers"),
    (["1/(s+1)", "--omega-l", "-1", "--beta-b", "1", "--pm", "45", "--ts", "0:1"], "omega_L must be positive"),
])
def test_bad_input_gives_clear_error_without_traceback(args, message):
    res = runner.invoke(app, ["evaluate", *args])
    assert res.exit_code == 2
    assert message in res.output
    assert "Traceback" not in res.output


@pytest.mark.parametrize("args", [
    ["evaluate", "1/(s+", "--omega-l", "1", "--beta-b", "1", "--pm", "45", "--ts", "0:1"],  # a library error
    ["evaluate", "1/(s+1)", "--pm", "45", "--ts", "0:1"],  # a command-line error
    ["eval", "compare", "only-one"],
])
def test_debug_shows_the_traceback_of_every_error(args):
    res = runner.invoke(app, ["--debug", *args])
    assert res.exit_code == 2
    assert "Traceback" in res.output and "error: " in res.output


def test_console_script_runs_and_help_is_light():
    out = subprocess.run([sys.executable, "-m", "controlagent.cli.app", "evaluate", *DEMO],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "SUCCESS" in out.stdout
    probe = ("import sys; from controlagent.cli.app import app; "
             "import typer.testing as t; t.CliRunner().invoke(app, ['--help']); "
             "print(sorted(m for m in ('matplotlib', 'llama_cpp', 'torch', 'control') if m in sys.modules))")
    mods = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert mods.stdout.strip() == "[]", mods.stdout + mods.stderr
