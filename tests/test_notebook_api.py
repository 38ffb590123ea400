"""The notebook-grade library: a loaded Agent, the cache of ca.design, routing, rich results, pictures."""

import json
import re
import subprocess
import sys

import control as ct
import numpy as np
import pytest
from matplotlib.figure import Figure
from typer.testing import CliRunner

import controlagent as ca
from controlagent.agents.proposers import PROPOSERS
from controlagent.cli.app import app
from controlagent.catalog.config import ConfigError
from controlagent.session import cached_agents
from llm_fixtures import needs_llama_cpp

runner = CliRunner()
DEMO = "19.95/(s+0.3897)"


@pytest.fixture()
def closed_cache():
    ca.close()
    yield
    ca.close()


# --------------------------------------------------------------------------- Agent and routing

def test_agent_designs_many_plants_and_closes():
    with ca.Agent(backend="expert", protocol="paper") as agent:
        designs = [agent.design(p, pm=45, ts=(1, 5)) for p in ("5/(s+2)", "1/(s*(s+1))", "10/(s^2+0.4*s+4)")]
        assert repr(agent).startswith("Agent(backend='expert'")
    assert all(d.success and d.protocol == "paper" for d in designs)
    assert [d.agent for d in designs] == [1, 4, 3] and designs[1].load_seconds == 0.0
    assert agent.closed
    with pytest.raises(ca.ControlAgentError, match="this Agent is closed"):
        agent.design("5/(s+2)", pm=45, ts=(1, 5))


def test_routing_is_computed_by_default_and_recorded(tmp_path):
    d = ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend="expert", out=tmp_path)
    route = json.loads(d.trace.read_text().splitlines()[0])
    assert route["kind"] == "route" and route["routing"] == "computed" and route["computed_agent"] == 1
    assert route["llm_agent"] is None and "load_seconds" in route and d.routing == "computed"


@pytest.mark.parametrize("kwargs, message", [
    ({"backend": "hand-rule", "protocol": "assisted"}, "backend 'hand-rule' runs only in the paper protocol"),
    ({"backend": "stepwise", "protocol": "assisted"}, "backend 'stepwise' runs only in the paper protocol"),
    ({"backend": "expert", "route": "llm"}, "has no language model to ask"),
    ({"backend": "expert", "route": "fast"}, "unknown route 'fast'"),
    ({"backend": "openai", "route": "computed", "trust_router": True, "base_url": "http://127.0.0.1:9/v1"},
     "trust_router follows the LLM's routing"),
])
def test_design_refuses_what_a_backend_cannot_do(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        ca.design("5/(s+2)", pm=60, ts=(0.5, 3), **kwargs)


def test_rule_backends_run_in_their_protocols(tmp_path):
    for backend in ("stepwise", "hand-rule"):
        assert ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend=backend, protocol="paper").iterations >= 1
        assert ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend=backend).protocol == "paper"  # their only one
    assert ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend="expert").protocol == "assisted"
    res = runner.invoke(app, ["design", "5/(s+2)", "--pm", "60", "--ts", "0.5:3", "--backend", "hand-rule", "--json",
                              "--out", str(tmp_path)])
    assert res.exit_code in (0, 1) and json.loads(res.stdout[res.stdout.index("{"):])["protocol"] == "paper"


def test_help_names_every_backend():
    doc = ca.design.__doc__
    assert all(f'"{name}"' in doc for name in PROPOSERS)


@pytest.mark.parametrize("flags, message", [
    (["--backend", "expert", "--route", "llm"], "has no language model to ask"),
    (["--backend", "hand-rule", "--protocol", "assisted"], "runs only in the paper protocol"),
])
def test_cli_refuses_routing_and_protocol_a_backend_cannot_use(tmp_path, flags, message):
    res = runner.invoke(app, ["design", "5/(s+2)", "--pm", "60", "--ts", "0.5:3", "--out", str(tmp_path), *flags])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output


@pytest.mark.llm
def test_ca_design_loads_the_embedded_model_once(closed_cache, tmp_path):
    needs_llama_cpp()
    from controlagent.llm import llamacpp

    first = ca.design("5/(s+2)", pm=60, ts=(0.5, 3), protocol="paper", max_iter=1)
    loaded = llamacpp._cached[1]
    later = [ca.design(p, pm=45, ts=(1, 12), protocol="paper", max_iter=1, out=tmp_path / str(i))
             for i, p in enumerate(("1/(s*(s+1))", "exp(-0.5*s)/(2*s+1)"))]
    assert llamacpp._cached[1] is loaded  # the very same llama.cpp model object: not reloaded
    assert first.load_seconds > 0 and all(d.load_seconds == 0 for d in later)
    assert first.adapter == "controlagent-paper-smollm2-135m-v12" and first.routing == "computed"
    assert first.route.llm_agent is None and len(cached_agents()) == 1
    route = json.loads(later[0].trace.read_text().splitlines()[0])
    assert route["routing"] == "computed" and route["load_seconds"] == 0
    asked = ca.design("1/(s*(s+1))", pm=45, ts=(4, 12), protocol="paper", max_iter=1, route="llm", out=tmp_path / "llm")
    route = json.loads(asked.trace.read_text().splitlines()[0])
    assert route["routing"] == "llm" and route["llm_agent"] in range(1, 7) and route["computed_agent"] == 4
    assert asked.agent == 4 and asked.load_seconds == 0  # the computed class wins without trust_router
    ca.close()
    assert cached_agents() == [] and llamacpp._cached is None


@pytest.mark.llm
def test_an_agent_holds_the_embedded_model(closed_cache):
    needs_llama_cpp()
    with ca.Agent(protocol="paper") as agent:
        assert agent.load_seconds > 0 and agent.adapter == "controlagent-paper-smollm2-135m-v12"
        d = agent.design(DEMO, pm=71.54, ts=(0.005, 3.726), max_iter=2)
        assert d.load_seconds == agent.load_seconds and d.iterations <= 2 and d.tokens["prompt"] > 100
        again = agent.design(DEMO, pm=71.54, ts=(0.005, 3.726), max_iter=1)
        assert again.load_seconds == 0


# --------------------------------------------------------------------------- evaluate with short names

def test_evaluate_takes_short_names_as_keywords_and_in_a_mapping():
    g, k = ct.tf([1], [1, 1]), ct.tf([2, 2], [1, 0])
    by_kw = ca.evaluate(g, k, pm=60, ts=(1, 3))
    by_map = ca.evaluate(g, k, {"pm": 60, "ts": (1, 3)})
    by_fields = ca.evaluate(g, k, {"phase_margin_min": 60, "settling_time_min": 1, "settling_time_max": 3})
    assert by_kw.success and by_kw.requirements == by_map.requirements == by_fields.requirements
    assert ca.evaluate(g, k, pm=60, ts="1:3", gm=6).requirements.gain_margin_min == 6
    assert ca.evaluate(g, k).success is None


@pytest.mark.parametrize("args, kwargs, message", [
    (({"pm": 60},), {}, "requirements need ts"),
    (({"pm": 60, "ts": (1, 3), "phase": 3},), {}, "unknown requirement name"),
    ((ca.Requirements(60, 1, 3),), {"pm": 60}, "either as one value or as pm"),
    (("pm>60",), {}, "requirements must be a Requirements, a mapping"),
    ((), {"pm": 60, "ts": (3, 1)}, "window"),
])
def test_evaluate_requirement_mistakes_are_clear_errors(args, kwargs, message):
    with pytest.raises(ca.ControlAgentError, match=message):
        ca.evaluate("1/(s+1)", "2(s+1)/s", *args, **kwargs)


# --------------------------------------------------------------------------- minimal K(s)

def test_a_trivial_lead_leaves_the_minimal_pi():
    plant = "1/(s*(s+1))"
    lead = ca.loop_shaping(plant, omega_l=0.5, beta_b=2.0, beta_l=1.0)
    pi = ca.loop_shaping(plant, omega_l=0.5, beta_b=2.0)
    assert lead.den == pi.den == (1.0, 0.0) and lead.num == pytest.approx(pi.num)
    assert lead.params["beta_l"] == 1.0
    assert ca.evaluate(plant, lead).metrics.phase_margin == pytest.approx(ca.evaluate(plant, pi).metrics.phase_margin)
    real = ca.loop_shaping(plant, omega_l=0.5, beta_b=2.0, beta_l=3.0)
    assert len(real.den) == 3


# --------------------------------------------------------------------------- notebook display

@pytest.fixture(scope="module")
def design():
    return ca.design(DEMO, pm=71.54, ts=(0.005, 3.726), backend="expert", protocol="paper")


def test_repr_is_short(design):
    text = repr(design)
    assert text.startswith("Design(success=True, agent=1, iterations=1") and len(text) < 220
    assert not _long_numbers(text), text  # 4 significant digits, no 17-digit floats
    e = ca.evaluate(DEMO, design.controller, design.requirements)
    assert repr(e).startswith("Evaluation(success=True") and not _long_numbers(repr(e))


def test_html_and_markdown_carry_the_verdicts_knobs_controller_and_iterations(design):
    page = design._repr_html_()
    assert "<table>" in page and "phase margin" in page and "PASS" in page and "omega_L" in page
    assert "K(s) = " in page and "meets every requirement" in page and "19.95" in page
    md = design._repr_markdown_()
    assert "| metric | measured | required | verdict |" in md and "| # | knobs |" in md
    e = ca.evaluate(DEMO, "0.01", pm=71.54, ts=(0.005, 3.726))
    assert not e.success and "FAIL" in e._repr_html_() and "| settling time (2%) |" in e._repr_markdown_()


def test_to_dict_carries_plant_and_requirements(design):
    payload = design.to_dict()
    assert payload["plant"] == {"num": [19.95], "den": [1.0, 0.3897], "delay": 0.0}
    assert payload["requirements"]["phase_margin_min"] == 71.54 and payload["routing"] == "computed"
    json.dumps(payload)


def test_step_response_arrays(design):
    t, y = design.step_response()
    assert t.shape == y.shape and t[0] == 0 and t[-1] >= design.requirements.settling_time_max
    assert abs(y[-1] - 1) < 0.02
    t2, y2 = design.step_response(np.linspace(0, 1, 11))
    assert len(t2) == 11 and y2[0] == pytest.approx(0, abs=1e-9)


def _long_numbers(text):
    """Numbers in ``text`` with more than 4 significant digits."""
    return [n for n in re.findall(r"\d+\.?\d*", text) if len(n.replace(".", "").lstrip("0")) > 4]


def _lines(fig):
    return [line for ax in fig.axes for line in ax.get_lines()]


def test_plot_returns_figures_with_the_required_margin_and_the_verdict(design):
    figs = design.plot()
    assert isinstance(figs.bode, Figure) and isinstance(figs.step, Figure)
    bode_title = figs.bode.axes[0].get_title()
    assert "required >= 71.54 deg: PASS" in bode_title
    phase_ax = figs.bode.axes[1]
    ref = -180.0
    levels = [line.get_ydata()[0] for line in phase_ax.get_lines() if len(set(line.get_ydata())) == 1]
    assert any(abs(v - (ref + 71.54)) < 1e-9 for v in levels), levels  # the required-PM line
    texts = " ".join(t.get_text() for t in phase_ax.texts)
    assert "required PM >= 71.54 deg" in texts and "wc = " in texts
    assert "required in [0.005, 3.726] s: PASS" in figs.step.axes[0].get_title()
    assert figs._repr_html_().count("data:image/png;base64,") == 2
    assert figs.bode._repr_png_()[:4] == b"\x89PNG"
    assert isinstance(design.plot("step"), Figure)
    with pytest.raises(ca.ControlAgentError, match="which must be"):
        design.plot("nyquist")


def test_an_unstable_loop_is_drawn_diverging_with_a_note():
    e = ca.evaluate("1/(s-1)", "0.5", pm=45, ts=(1, 5))
    assert not e.metrics.stable
    fig = e.plot("step")
    ys = np.concatenate([line.get_ydata() for line in _lines(fig)])
    assert np.max(np.abs(ys)) > 50  # e^{0.5 t} drawn until it has clearly diverged
    notes = " ".join(t.get_text() for t in fig.axes[0].texts)
    assert "UNSTABLE" in notes and "0.5" in notes and "FAIL" in fig.axes[0].get_title()
    t, y = e.step_response()
    assert y[-1] > 50 * abs(y[1])


def test_failed_pm_shows_fail_on_the_bode_plot():
    e = ca.evaluate("1/(s*(s+1))", ca.loop_shaping("1/(s*(s+1))", 3.0, 0.5), pm=60, ts=(1, 5))
    assert not e.verdicts["phase_margin"].ok
    assert ": FAIL" in e.plot("bode").axes[0].get_title()


def test_plotting_imports_no_pyplot():
    code = ("import sys, controlagent as ca\n"
            "d = ca.design('5/(s+2)', pm=60, ts=(0.5, 3), backend='expert')\n"
            "d.plot(); d._repr_html_(); print('matplotlib.pyplot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
