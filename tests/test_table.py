"""Python's design table, the compact prompts, and the teacher's perturbed starts."""

from __future__ import annotations

import json

import pytest

from controlagent.agents.expert import propose
from controlagent.agents.loop import DesignContext, LoopOptions, build_messages, run_design
from controlagent.agents.proposers import RuleProposer
from controlagent.agents.specs import AGENTS
from controlagent.agents.table import design_table, label, render_table
from controlagent.control.evaluator import measure
from controlagent.errors import ControlAgentError
from controlagent.control.loopshape import loop_shaping
from controlagent.agents.memory import Attempt, DesignMemory, brief_attempt
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements, assess
from controlagent.outputs.trace_file import TraceWriter, read_trace
from controleval.tasks import TASK_TYPES, load_tasks

DEMO = parse_plant("19.95/(s+0.3897)")
REQ = Requirements(71.54, 0.005, 3.726, 1e-4)


def _attempt(plant, req, agent, knobs):
    c = loop_shaping(plant, *knobs)
    perf = measure(plant, c)
    return Attempt(list(knobs), perf, assess(perf, req), c)


@pytest.fixture(scope="module")
def shipped():
    from importlib import resources

    return load_tasks(resources.files("controleval") / "data")


def test_expert_pick_is_a_row_of_every_table(shipped) -> None:
    """The table always holds the expert's answer, at the index it reports; rows are unique, by omega_L."""
    for t in TASK_TYPES:
        for task in shipped[t][:4]:
            history: list[Attempt] = []
            for _ in range(3):
                rows, pick = design_table(task.agent, task.plant, task.requirements, history)
                expected = propose(task.agent, task.plant, task.requirements, history).parameter
                assert rows[pick].parameter == expected
                knobs = [tuple(r.parameter) for r in rows]
                assert len(set(knobs)) == len(knobs) and knobs == sorted(knobs)
                # a deliberately slow design next, so later tables are built from feedback
                wrong = [expected[0] * 0.3, *expected[1:]]
                history.append(_attempt(task.plant, task.requirements, task.agent, wrong))


def test_first_table_offers_the_rules_of_thumb() -> None:
    rows, pick = design_table(1, DEMO, REQ, [])
    rules = [r.rule for r in rows]
    assert rows[pick].rule == "Ts ~ 3.9/omega_L"
    assert any("8/omega_L" in r for r in rules) and len(rows) >= 2
    # Ts goal 0.005 + 0.45 (3.726 - 0.005) = 1.679 s, so the first-order rule gives 3.912 / 1.679
    assert rows[pick].parameter[0] == pytest.approx(3.912 / 1.6794, rel=2e-3)


def test_after_a_slow_design_the_table_offers_the_rescaled_bandwidth() -> None:
    slow = _attempt(DEMO, REQ, 1, [0.5, 1.3])
    assert slow.performance.settling_time > REQ.settling_time_max
    rows, pick = design_table(1, DEMO, REQ, [slow])
    assert rows[pick].rule == "scaling by the measured Ts ratio" and rows[pick].parameter[0] > 0.5
    assert any(r.rule == "same bandwidth" and r.parameter[0] == 0.5 for r in rows)


def test_table_in_prompts_full_and_compact_and_switch() -> None:
    spec = AGENTS[1]
    mem = DesignMemory(spec.knob_names)
    full = build_messages(spec, DEMO, REQ, mem, LoopOptions())[1]["content"]
    rows, _ = design_table(1, DEMO, REQ, [])
    assert render_table(rows, spec.knob_names) in full and "A: [omega_L=" in full and "PM aim" in full
    compact = build_messages(spec, DEMO, REQ, mem, LoopOptions(compact=True))[1]["content"]
    assert "Python options:\nA [" in compact and "omega_L=" not in compact
    assert "Need: stable, PM >= 71.54 deg, Ts in [0.005, 3.726] s, sse <= 0.0001" in compact
    assert len(compact) < len(full) / 1.5
    off = build_messages(spec, DEMO, REQ, mem, LoopOptions(protocol="paper"))[1]["content"]
    assert "candidate designs" not in off and "A: [" not in off
    coeffs = build_messages(spec, DEMO, REQ, mem, LoopOptions(python_agent=False))[1]["content"]
    assert "candidate designs" not in coeffs  # the table's knobs mean nothing without the Python agent


def test_compact_memory_and_feedback_lines() -> None:
    spec = AGENTS[1]
    mem = DesignMemory(spec.knob_names)
    slow = _attempt(DEMO, REQ, 1, [0.5, 1.3])
    mem.add(slow)
    text = build_messages(spec, DEMO, REQ, mem, LoopOptions(compact=True))[1]["content"]
    ts = slow.performance.settling_time
    assert f"#1 [0.5, 1.3] PM {slow.performance.phase_margin:.4g} deg, Ts {ts:.4g} s" in text
    assert f"Last design: Ts {ts:.4g} s > 3.726 s, too slow" in text
    unstable = Attempt([1.0, 2.0], measure(parse_plant("1/(s-1)"), loop_shaping(parse_plant("1/(s-1)"), 0.1, 3.0)))
    assert brief_attempt(2, unstable) == "#2 [1, 2] unstable"
    assert brief_attempt(3, Attempt([], error="bad JSON")) == "#3 [] rejected: bad JSON"


def test_assessment_brief_names_each_failure() -> None:
    req = Requirements(60, 5.0, 10.0, 1e-4, gain_margin_min=40, overshoot_max=1e-6)
    perf = measure(DEMO, loop_shaping(DEMO, 40.0, 0.1))
    text = assess(perf, req).brief()
    assert f"Ts {perf.settling_time:.4g} s < 5 s, too fast" in text
    assert f"PM {perf.phase_margin:.4g} short of >= 60 deg" in text
    assert "overshoot 84.59 over <= 1e-06%" in text and "GM" not in text  # an infinite GM meets 40 dB
    assert assess(measure(DEMO, loop_shaping(DEMO, 3.0, 3.16)), REQ).brief() == ""


def test_expert_names_its_row_and_perturbed_starts_are_marked(tmp_path) -> None:
    spec = AGENTS[1]
    ctx = DesignContext(spec, DEMO, REQ, ())
    a = RuleProposer("expert").propose([], spec.schema(), ctx, LoopOptions())
    rows, pick = design_table(1, DEMO, REQ, [])
    assert a.parsed == {"design": f"Row {label(pick)}: {rows[pick].rule}.", "parameter": rows[pick].parameter}
    assert a.teach
    full = RuleProposer("expert").propose([], spec.schema(), ctx, LoopOptions(protocol="paper"))
    assert full.parsed["parameter"] == rows[pick].parameter and "Aiming at Ts" in full.parsed["design"]
    bad = RuleProposer("expert", perturb=1.0, seed=3).propose([], spec.schema(), ctx, LoopOptions())
    again = RuleProposer("expert", perturb=1.0, seed=3).propose([], spec.schema(), ctx, LoopOptions())
    assert not bad.teach and bad.parsed == again.parsed and bad.parsed["parameter"] != rows[pick].parameter
    with pytest.raises(ValueError):
        RuleProposer("expert", perturb=2.0)
    trace = tmp_path / "t.jsonl"
    narrow = Requirements(71.54, 1.5, 2.0, 1e-4)  # a bandwidth off by 2x or more misses it
    with TraceWriter(trace) as tw:
        result = run_design(DEMO, narrow, RuleProposer("expert", perturb=1.0, seed=3), spec, trace=tw)
    assert result.success and result.iterations >= 2
    teach = [r["teach"] for r in read_trace(trace) if r["kind"] == "iteration"]
    assert teach[0] is False and all(teach[1:])


def test_dataset_skips_answers_marked_not_to_teach(tmp_path) -> None:
    from controlagent.finetune.data import examples_from_trace

    trace = tmp_path / "t.jsonl"
    req = Requirements(71.54, 1.5, 2.0, 1e-4)
    with TraceWriter(trace) as tw:
        # what the task was (as `controlagent design` records it), so the data builder can verify the success
        tw.write("route", task=None, plant=DEMO.to_dict(), requirements=req.to_dict())
        run_design(DEMO, req, RuleProposer("expert", perturb=1.0, seed=3), AGENTS[1], LoopOptions(compact=True), trace=tw)
    records = [r for r in read_trace(trace) if r["kind"] == "iteration"]
    examples = examples_from_trace(trace)
    assert len(examples) == len(records) - 1
    assert all(json.loads(e.answer)["design"].startswith("Row ") for e in examples)
    assert "Tried:\n#1" in examples[0].messages[1]["content"]


def test_the_paper_protocol_drops_the_table_and_rule_methods_need_it() -> None:
    from controleval.methods import MethodError, RunConfig

    assert not LoopOptions(protocol="paper").table and LoopOptions().table
    assert not LoopOptions(python_agent=False).table
    assert RunConfig("controlagent").run_protocol == "assisted" and RunConfig("hand-rule").run_protocol == "paper"
    with pytest.raises(MethodError, match="only in the paper protocol"):
        RunConfig("stepwise", protocol="assisted").check()
    with pytest.raises(ControlAgentError, match="unknown protocol"):
        RunConfig("expert", protocol="papers").check()
    with pytest.raises(MethodError, match="teacher option"):
        RunConfig("controlagent", perturb=0.5).check()
