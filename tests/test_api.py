"""The library API (`import controlagent as ca`): design, evaluate, conversions, and the CLI built on it."""

import json
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import control as ct
import numpy as np
import pytest
from scipy import signal
from typer.testing import CliRunner

import controlagent as ca
from controlagent.agents.proposers import PROPOSERS, make_proposer, proposer_kind
from controlagent.cli.app import app
from controlagent.catalog.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_acceptance_script_python_control_round_trip():
    g = ct.tf([19.95], [1, 0.3897])
    d = ca.design(g, pm=71.54, ts=(0.005, 3.726), backend="expert")
    assert d.success and d.agent == 1 and d.iterations >= 1 and d.trace is None
    assert d.metrics.phase_margin >= 71.54 and 0.005 <= d.metrics.settling_time <= 3.726
    assert set(d.verdicts) >= {"stability", "phase_margin", "settling_time"} and all(v.ok for v in d.verdicts.values())
    k = d.controller.to_control()
    assert isinstance(k, ct.TransferFunction)
    closed = ct.feedback(g * k, 1)
    ts = d.metrics.settling_time
    info = ct.step_info(closed, T=np.linspace(0, 10 * ts, 20001))
    assert info["SettlingTime"] == pytest.approx(ts, rel=0.01)
    assert ct.margin(g * k)[1] == pytest.approx(d.metrics.phase_margin, abs=1e-3)


def test_design_writes_outputs_only_when_asked_and_reports_progress(tmp_path):
    lines = []
    d = ca.design("5/(s+2)", pm=60, ts="0.5:3", backend="expert", out=tmp_path / "o", progress=lines.append)
    assert d.trace == tmp_path / "o" / "trace.jsonl" and d.trace.is_file() and d.report.is_file()
    assert set(d.plots) == {"bode", "step"} and lines[0].startswith("agent 1") and lines[1].startswith("#1")
    payload = d.to_dict()
    assert payload["success"] and payload["trace"] == str(d.trace) and payload["route"]["agent"] == 1
    json.dumps(payload)


def test_protocols_switch_the_design_table(tmp_path):
    prompts = {}
    for protocol in ("assisted", "paper"):
        d = ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend="expert", protocol=protocol, out=tmp_path / protocol)
        iteration = [json.loads(x) for x in d.trace.read_text().splitlines() if '"iteration"' in x][0]
        prompts[protocol] = iteration["messages"][1]["content"]
        assert d.success
    assert "Python" in prompts["assisted"] and "Python" not in prompts["paper"]
    with pytest.raises(ValueError, match="protocol must be one of 'paper', 'assisted'"):
        ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend="expert", protocol="fast")


def test_evaluate_accepts_every_form_and_requirements_are_optional():
    e = ca.evaluate("1/(s+1)", ([2, 2], [1, 0]))
    assert e.success is None and e.verdicts == {} and e.metrics.phase_margin == pytest.approx(90.0)
    forms = [signal.lti([2, 2], [1, 0]), ct.tf([2, 2], [1, 0]), "2(s+1)/s", ca.Controller.from_coeffs([2, 2], [1, 0])]
    for k in forms:
        r = ca.evaluate(ct.tf([1], [1, 1]), k, {"phase_margin_min": 60, "settling_time_min": 0.5,
                                                 "settling_time_max": 3})
        assert r.success and r.metrics.settling_time == pytest.approx(np.log(50) / 2, rel=1e-9)
    assert ca.evaluate("1/(s+1)", ([2, 2], [1, 0]), ca.Requirements(95, 0.5, 3)).success is False


def test_plants_from_python_control_scipy_and_tuples():
    assert ca.as_plant(ct.tf([8.79], [1, 4]), delay=0.14) == ca.parse_plant("8.79*exp(-0.14s)/(s+4)")
    assert ca.as_plant(([8.79], [1, 4], 0.14)).agent == 5
    assert ca.as_plant(ct.ss(ct.tf([1], [1, 3, 2]))).order == 2
    assert ca.as_plant(signal.ZerosPolesGain([], [-1, -2], 3)).num == (3.0,)
    assert ca.as_plant(signal.lti([1], [1, 2])).den == (1.0, 2.0)
    assert ca.as_plant((np.array([1.0]), np.array([1.0, 2.0]))).den == (1.0, 2.0)


@pytest.mark.parametrize("obj, error, match", [
    (3.0, TypeError, "from an object of type 'float'"),
    ({"num": [1]}, TypeError, "from an object of type 'dict'"),
    (([1], [1, 2], 0.1, 4), TypeError, r"\(num, den\) or \(num, den, delay\)"),
    (ct.tf([[[1]], [[2]]], [[[1, 1]], [[1, 2]]]), ValueError, "MIMO"),
    (ct.tf([1], [1, 1], 0.1), ValueError, "discrete-time"),
    (signal.dlti([1], [1, 0.5]), ValueError, "discrete-time"),
    (signal.lti([[1], [2]], [1, 2]), ValueError, "several outputs"),
    (([1], [1, float("nan")]), ValueError, r"den\[1\] = nan is not finite"),
    (([1], [[1, 2], [3, 4]]), ValueError, "flat lists"),
])
def test_plant_conversion_errors_name_the_problem(obj, error, match):
    with pytest.raises(error, match=match):
        ca.as_plant(obj)


def test_delays_and_conversions_back():
    with pytest.raises(ValueError, match="already has a delay"):
        ca.as_plant("exp(-0.1s)/(s+1)", delay=0.2)
    g = ca.parse_plant("2*exp(-0.5s)/(s+1)")
    with pytest.raises(ValueError, match="pade_order"):
        g.to_control()
    assert g.to_control(pade_order=3).den[0][0].size == 5
    k = ca.loop_shaping(g, 0.5, 3.0)
    back = ca.as_controller(k.to_scipy())
    assert np.allclose(back.num, k.num) and np.allclose(back.den, k.den)
    assert np.isclose(complex(k.to_control()(0.7j)), complex(k.response(0.7)))
    with pytest.raises(ValueError, match="cannot hold a delay"):
        ca.as_controller(([1], [1, 1], 0.3))


def test_public_names_are_stable():
    assert sorted(ca.__all__) == sorted([
        "PROTOCOLS", "Agent", "ControlAgentError", "Controller", "ControllerError", "Design", "Evaluation", "Plant",
        "PlantError", "Requirements", "RequirementsError", "__version__", "as_controller", "as_plant", "close",
        "design", "evaluate", "loop_shaping", "parse_plant", "requirements"])
    assert all(hasattr(ca, name) for name in ca.__all__)


IMPORT_ALL = """
import importlib, json, os, pkgutil, sys, warnings
import numpy, threadpoolctl
import matplotlib
before = (threadpoolctl.threadpool_info(), list(warnings.filters), dict(os.environ),
          matplotlib.rcParams._get_backend_or_none())
import controlagent, controlagent.finetune, controleval
names = []
for pkg in (controlagent, controlagent.finetune, controleval):
    names += [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
for name in names:
    importlib.import_module(name)
after = (threadpoolctl.threadpool_info(), list(warnings.filters), dict(os.environ),
         matplotlib.rcParams._get_backend_or_none())
print(json.dumps({"modules": len(names), "same": [a == b for a, b in zip(before, after)]}))
"""


def test_importing_any_module_changes_no_global_state():
    # scipy is imported up front: it brings its own BLAS, which is not the package's doing
    code = "import scipy.optimize, scipy.signal\n" + IMPORT_ALL
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["modules"] > 45 and result["same"] == [True, True, True, True]


def test_the_issues_threadpool_check_prints_true():
    code = ("import threadpoolctl, numpy; a = threadpoolctl.threadpool_info(); import controlagent, "
            "controlagent.control.evaluator; print(a == threadpoolctl.threadpool_info())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_evaluate_pins_blas_only_while_it_runs():
    from threadpoolctl import threadpool_info

    from controlagent.control import _blas

    seen = []
    original = _blas.single_thread_blas

    def spy():
        cm = original()

        class Wrapped:
            def __enter__(self):
                cm.__enter__()
                seen.append([i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"])

            def __exit__(self, *exc):
                return cm.__exit__(*exc)
        return Wrapped()

    before = threadpool_info()
    import controlagent.control.evaluator as analysis
    analysis.single_thread_blas, saved = spy, analysis.single_thread_blas
    try:
        ca.evaluate("1/(s+1)", ([2, 2], [1, 0]))
    finally:
        analysis.single_thread_blas = saved
    assert seen and all(n == 1 for n in seen[0]) and threadpool_info() == before


# --------------------------------------------------------------------------- one factory, one CLI

def test_a_rule_registered_as_plugins_register_designs_through_the_same_factory():
    from controlagent.agents.rules import stepwise
    from controlagent.llm.factory import _BACKENDS, BackendInfo, register_backend

    register_backend("stepwise-again", stepwise, info=BackendInfo(frozenset({"perturb"}), rule=True,
                                                                   protocols=("paper",)))
    try:
        kind = proposer_kind("stepwise-again")
        assert not kind.llm and kind.protocols == ("paper",) and "stepwise-again" not in PROPOSERS
        d = ca.design("1/(s+1)", pm=45, ts=(1, 5), backend="stepwise-again")
        same = ca.design("1/(s+1)", pm=45, ts=(1, 5), backend="stepwise")
        assert d.protocol == "paper" and d.success == same.success and d.controller.params == same.controller.params
        with pytest.raises(ConfigError, match="runs only in the paper protocol"):
            ca.design("1/(s+1)", pm=45, ts=(1, 5), backend="stepwise-again", protocol="assisted")
    finally:
        _BACKENDS.pop("stepwise-again", None)


def test_every_proposer_kind_is_built_by_the_factory_and_refuses_what_it_cannot_use():
    assert set(PROPOSERS) == {"llamacpp", "openai", "expert", "stepwise", "hand-rule"}
    with pytest.raises(ConfigError, match="backend 'expert' cannot use --model, --adapter; drop them"):
        make_proposer("expert", model="m", adapter="a")
    with pytest.raises(ConfigError, match="backend 'openai' cannot use --adapter"):
        make_proposer("openai", adapter="my-lora", base_url="http://127.0.0.1:9/v1")
    with pytest.raises(ConfigError, match="backend 'llamacpp' cannot use --base-url"):
        make_proposer("llamacpp", base_url="http://127.0.0.1:9/v1")
    with pytest.raises(ConfigError, match="unknown backend 'nonsense'"):
        proposer_kind("nonsense")
    told = []
    p = make_proposer("openai", base_url="http://127.0.0.1:9/v1", model="m", on_load=told.append)
    p.close()
    assert told == [] and p.backend == "openai"  # nothing is 'loaded' for an HTTP backend
    assert proposer_kind("llamacpp").local and not proposer_kind("openai").local


def test_config_file_backend_expert_is_accepted(tmp_path, monkeypatch):
    cfg = tmp_path / "config.toml"
    cfg.write_text('[llm]\nbackend = "expert"\n')
    monkeypatch.setenv("CONTROLAGENT_CONFIG", str(cfg))
    res = runner.invoke(app, ["design", "5/(s+2)", "--pm", "60", "--ts", "0.5:3", "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert "backend expert" in res.output and "loading model" not in res.output


@pytest.mark.parametrize("flags, message", [
    (["--backend", "expert", "--model", "smollm2-135m-instruct"], "backend 'expert' cannot use --model"),
    (["--backend", "openai", "--adapter", "x", "--base-url", "http://127.0.0.1:9/v1"],
     "backend 'openai' cannot use --adapter"),
])
def test_design_refuses_flags_the_backend_cannot_use(tmp_path, flags, message):
    res = runner.invoke(app, ["design", "5/(s+2)", "--pm", "60", "--ts", "0.5:3", "--out", str(tmp_path), *flags])
    assert res.exit_code == 2 and message in res.output and "loading model" not in res.output


def test_version_flag():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"controlagent {ca.__version__}"


# --------------------------------------------------------------------------- examples

@pytest.mark.parametrize("script, expect", [
    ("python_control.py", "python-control: PM ="),
    ("batch.py", "every design met its requirements"),
])
def test_examples_run(tmp_path, script, expect):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    args = [sys.executable, str(ROOT / "examples" / script)] + ([str(tmp_path)] if script == "python_control.py" else [])
    out = subprocess.run(args, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert expect in out.stdout
    if script == "python_control.py":
        assert (tmp_path / "bode.png").stat().st_size > 5000 and (tmp_path / "step.png").stat().st_size > 5000


def test_no_module_is_walked_twice():
    import controleval

    names = [m.name for pkg in (ca, controleval) for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
    assert len(names) == len(set(names))


def test_shipped_files_record_no_machine_paths():
    shipped = [p for d in ("models", "prompts", "finetune/recipes") for p in (ROOT / d).rglob("*")
               if p.is_file() and p.suffix in (".json", ".toml", ".txt", ".jinja")]
    assert len(shipped) > 20
    for path in shipped:
        text = path.read_text(encoding="utf-8")
        for marker in ("/work/", "/home/", "/root/", "/Users/", "/tmp/", ".venv", "site-packages"):
            assert marker not in text, f"{path.relative_to(ROOT)} records a machine path ({marker})"


def test_nothing_cites_a_document_outside_the_repository():
    files = [p for p in ROOT.rglob("*") if p.suffix in (".py", ".md") and ".venv" not in p.parts and p.is_file()]
    word = "SP" + "EC"  # spelled apart so that this file does not match itself
    cited = [str(p.relative_to(ROOT)) for p in files if word in p.read_text(encoding="utf-8")]
    assert cited == []
    for name in ("controller", "evaluator", "design-loop", "controleval", "metrics"):
        assert (ROOT / "docs" / f"{name}.md").is_file()


# ----------------------------------------------------------------------------- issue 17, class 6

def test_numpy_scalars_and_fractions_are_taken_as_floats(tmp_path: Path) -> None:
    from fractions import Fraction

    d = ca.design("19.95/(s+0.3897)", pm=np.float32(71.54), ts=(Fraction(1, 200), np.float64(3.726)),
                  sse=np.float16(0.5), backend="expert", seed=np.int64(3), max_iter=np.int32(5), out=tmp_path)
    assert d.success and d.requirements.phase_margin_min == float(np.float32(71.54))
    records = [json.loads(line) for line in (tmp_path / "trace.jsonl").read_text().splitlines()]
    assert len(records) >= 3  # route, an iteration, final: nothing failed to serialise
    assert type(d.requirements.settling_time_min) is float and d.requirements.settling_time_min == 0.005


@pytest.mark.parametrize("kwargs, message", [
    ({"seed": 1.5}, "seed must be a whole number"),
    ({"seed": True}, "seed must be a number"),
    ({"pm": True}, "pm must be a number"),
    ({"pm": "60"}, "pm must be a number"),
    ({"ts": ("0.1", 3)}, r"ts\[0\] must be a number"),
    ({"backend": ""}, "backend must not be empty"),
    ({"backend": 3}, "backend must be a string"),
    ({"model": "  "}, "model must not be empty"),
    ({"max_iter": 10**6}, "max_iter must be within"),
    ({"max_iter": 2.5}, "max_iter must be a whole number"),
    ({"temperature": np.bool_(True)}, "temperature must be a number"),
    ({"pm": 10**400}, "too large"),
])
def test_api_refuses_what_is_not_a_number_or_a_name(kwargs: dict, message: str) -> None:
    from controlagent.arguments import ArgumentError

    options = {"pm": 60, "ts": (0.1, 10), "backend": "expert", **kwargs}
    with pytest.raises(ArgumentError, match=message):
        ca.design("1/(s+1)", **options)


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 89), st.sampled_from([float, np.float32, np.float64, np.int64, int, "fraction"]))
def test_requirements_are_the_same_whatever_number_type(pm: int, kind: object) -> None:
    from fractions import Fraction

    convert = (lambda v: Fraction(v)) if kind == "fraction" else kind
    req = ca.requirements(convert(pm), (convert(1), convert(5)))  # type: ignore[operator]
    assert req == ca.requirements(float(pm), (1.0, 5.0))
    assert json.dumps(req.to_dict())
