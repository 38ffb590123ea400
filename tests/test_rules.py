"""The paper protocol: its prompt, the stepwise teacher, the hand-rule floor, protocol records."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from hypothesis import given, strategies as st

from controlagent.agents.loop import Answer, LoopOptions, build_messages, poles_line, run_design
from controlagent.agents.proposers import RuleProposer
from controlagent.agents.rules import hand_rule, stepwise
from controlagent.agents.specs import AGENTS
from controlagent.control.evaluator import measure
from controlagent.errors import ControlAgentError
from controlagent.control.loopshape import loop_shaping
from controlagent.agents.memory import Attempt, DesignMemory, crossover_order, paper_attempt
from controlagent.control.plant import Plant, parse_plant
from controlagent.control.requirements import Requirements, assess
from controleval.methods import RunConfig
from controleval.runner import load_task_set, read_manifest, read_results, run

HIGHER = parse_plant("100/(s^3 + 4s^2 + 29s + 50)")  # poles -2, -1 +- 4.9j
REQ = Requirements(45, 0.5, 6.0)


class Scripted:
    """Answers with the stepwise rule and keeps every prompt it was shown."""

    backend, model, adapter = "scripted", "stepwise", None

    def __init__(self) -> None:
        self.prompts: list[str] = []

    def propose(self, messages, schema, context, options) -> Answer:
        self.prompts.append(messages[0]["content"] + "\n" + messages[1]["content"])
        p = stepwise(context.spec.number, context.plant, context.requirements, context.attempts)
        parsed = {"design": p.design, "parameter": p.parameter}
        return Answer(json.dumps(parsed), parsed)


def test_paper_prompt_holds_plant_facts_memory_and_feedback_but_no_candidate_numbers() -> None:
    proposer = Scripted()
    result = run_design(HIGHER, REQ, proposer, options=LoopOptions(protocol="paper", compact=True, max_iter=5))
    assert result.iterations == 5  # the second design puts the zero on the lag at -2, at the first's crossover
    later = proposer.prompts[-1]
    assert "Poles: -2, -1±4.9j" in later and "Need: stable, PM >= 45 deg, Ts in [0.5, 6] s" in later
    assert "#1 [2, 3, 3] PM 0.36 deg short, Ts 460 s slow" in later and "Last design:" in later
    assert "Python options" not in later and "Row" not in later and "rescale" not in later
    order = next(line for line in later.splitlines() if line.startswith("By omega_L: "))
    crossovers = [float(item.split()[0]) for item in order.removeprefix("By omega_L: ").split(", ")]
    assert crossovers == sorted(crossovers) and len(crossovers) == len(set(crossovers)) >= 3
    assert "By omega_L:" not in proposer.prompts[1]  # one design tried: nothing to order
    # every number of the chat is the plant's, the requirements', the measured memory's, or a rule in words
    user = later.split("\n", 1)[1]
    allowed = {"12", "3", "2", "10", "0.7", "1", "0", "4"}  # constants of the written rules
    shown = set(re.findall(r"\d+(?:\.\d+)?", user))
    memory = "\n".join(line for line in later.splitlines() if line.startswith(("#", "Last", "Plant", "Poles", "Need", "By omega_L")))
    assert shown <= set(re.findall(r"\d+(?:\.\d+)?", memory)) | allowed


def test_assisted_prompt_still_carries_the_table() -> None:
    mem = DesignMemory(AGENTS[6].knob_names)
    text = build_messages(AGENTS[6], HIGHER, REQ, mem, LoopOptions(compact=True))[1]["content"]
    assert "Python options:" in text


def test_the_crossover_order_puts_a_bracket_side_by_side() -> None:
    plant, req = parse_plant("5/(s+2)"), Requirements(60, 1.0, 1.2)
    perf = {w: measure(plant, loop_shaping(plant, w, 3.0)) for w in (1.0, 16.0, 2.0, 8.0)}
    tried = [Attempt([w, 3.0], p, assess(p, req)) for w, p in perf.items()]
    assert crossover_order(tried, req) == "By omega_L: 1 slow, 2 slow, 8 fast, 16 fast"
    broken = [Attempt([0.0, 3.0], error="omega_L = 0 is below its bound"), *tried[:1]]
    assert crossover_order(broken, req) is None and crossover_order([], req) is None
    mem = DesignMemory(AGENTS[1].knob_names)
    for a in tried:
        mem.add(a)
    assisted = build_messages(AGENTS[1], plant, req, mem, LoopOptions(compact=True))[1]["content"]
    paper = build_messages(AGENTS[1], plant, req, mem, LoopOptions(compact=True, protocol="paper"))[1]["content"]
    assert "By omega_L" not in assisted and paper.count("By omega_L: ") == 1


def test_poles_line_and_paper_memory_line() -> None:
    assert poles_line(parse_plant("10/((s+1)(s-2))")) == "-1, 2"
    assert poles_line(parse_plant("1/(s^2)")) == "0, 0"
    assert paper_attempt(3, Attempt([9.2, 3, 6]), REQ, True).startswith("#3 [9.2, 3, 6] rejected")


@given(st.lists(st.sampled_from([-3.0, -0.5, 0.0, 0.5, 2.0]), min_size=1, max_size=4))
def test_a_plant_is_stable_marginal_or_unstable_by_its_rightmost_pole(poles) -> None:
    plant = Plant((1.0,), tuple(float(c) for c in np.poly(poles)))
    expected = "unstable" if max(poles) > 0 else "marginal" if max(poles) == 0 else "stable"
    assert plant.stability == expected and (expected == "stable") == plant.is_stable


def test_stepwise_moves_double_halve_bracket_and_show_their_arithmetic() -> None:
    plant = parse_plant("5/(s+2)")
    req = Requirements(60, 0.5, 3.5)
    first = stepwise(1, plant, req, [])
    assert first.design == "start: 12/4 = 3; beta_b 3" and first.parameter == [3.0, 3.0]
    proposer = Scripted()
    narrow = Requirements(60, 1.0, 1.2)
    result = run_design(plant, narrow, proposer, options=LoopOptions(protocol="paper", compact=True))
    designs = [a.design for a in result.attempts]
    assert result.success
    assert any(d.startswith("between ") and "; /2 = " in d for d in designs)
    for d in designs:  # every written product is right to the digits shown
        for a, b, c in re.findall(r"2\*([\d.]+) = ([\d.]+)()", d):
            assert float(b) == pytest.approx(2 * float(a), rel=0.05)


def test_stepwise_backs_a_stable_plant_off_to_pure_integral_after_two_unstable_designs() -> None:
    plant = parse_plant("40/(s^3 + 1.4s^2 + 16.4s + 16)")  # a lightly damped pair at 4 rad/s
    result = run_design(plant, Requirements(45, 1, 56.9), Scripted(), options=LoopOptions(protocol="paper", compact=True))
    assert result.success
    assert any(a.design.startswith("unstable twice: pure integral") for a in result.attempts)


def test_stepwise_buys_phase_above_an_unstable_pole_once_the_pi_shape_is_spent() -> None:
    # a first-order unstable plant with a PM bound near 90 deg: the old teacher kept
    # [240, 48] forever at PM 87.4; the shape doubles to its bound, then the crossover climbs
    plant, req = parse_plant("14.5681/(s - 5.83976)"), Requirements(88.557, 0.00015, 0.236)
    result = run_design(plant, req, Scripted(), options=LoopOptions(protocol="paper", compact=True))
    designs = [a.design for a in result.attempts]
    assert result.success and "keep" not in designs
    assert any(d.startswith("PM short: beta_b 2*48 = 96") for d in designs)
    assert result.attempts[-1].parameter[1] <= AGENTS[result.agent].knobs[1].high
    shape_spent = stepwise(result.agent, plant, req, [Attempt([240.0, 96.0], measure(plant, loop_shaping(plant, 240.0, 96.0)))])
    assert shape_spent.design == "PM short: 2*240 = 480" and shape_spent.parameter == [480.0, 96.0]
    around_stable = run_design(HIGHER, REQ, Scripted(), options=LoopOptions(protocol="paper", compact=True))
    assert not any(a.design.startswith("PM short: 2*") for a in around_stable.attempts)  # never raised for phase


def test_rule_methods_run_in_the_paper_protocol_and_record_it(tmp_path) -> None:
    tasks = load_task_set("builtin")
    out = tmp_path / "hand"
    run(tasks, RunConfig("hand-rule"), out, types=["first_order_stable_fast"], limit=3, progress=None)
    assert read_manifest(out)["protocol"] == "paper" and read_manifest(out)["model"] == "hand-rule"
    rows = read_results(out)
    assert len(rows) == 3 and {r.protocol for r in rows.values()} == {"paper"}
    trace = next((out / "traces").rglob("*.jsonl")).read_text()
    assert '"protocol": "paper"' in trace and "omega_L = 4/" in trace
    expert = tmp_path / "expert"
    run(tasks, RunConfig("expert"), expert, types=["first_order_stable_fast"], limit=1, progress=None)
    with pytest.raises(ControlAgentError, match='protocol: "assisted" there, "paper" now'):
        run(tasks, RunConfig("expert", protocol="paper"), expert, types=["first_order_stable_fast"], limit=1,
            progress=None)


def test_hand_rule_is_one_significant_digit() -> None:
    p = hand_rule(6, HIGHER, REQ, [])
    assert p.parameter == [1.0, 3.0, 3.0]  # 4 / 3.25 rounds to 1
    proposer = RuleProposer("hand-rule")
    result = run_design(HIGHER, REQ, proposer, options=LoopOptions(protocol="paper", max_iter=5))
    for a in result.attempts:
        assert all(len(f"{v:g}".replace("0.", "").strip("0").replace(".", "")) <= 1 for v in a.parameter)
