"""The checks of what written steps claim: the teacher passes them, slips are named, any text is read."""

from __future__ import annotations

import json

from hypothesis import given, settings, strategies as st

from controlagent.agents.loop import Answer, DesignContext, LoopOptions, rejection, run_design
from controlagent.agents.rules import STEP_CONSTANTS, STEP_WORDS, stepwise
from controlagent.agents.specs import AGENTS
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements
from controlagent.checks.claims import claimed, mismatches, step_defects, ungrounded, wrong_way
from controleval.engineering import training_tasks
from controleval.generate import generate
from controleval.tuning import training_tasks as tuning_tasks

NAMES = ("omega_L", "beta_b", "beta_l")


class Checked:
    """Answers with the stepwise rule and records every check the loop would make of it."""

    backend, model, adapter = "scripted", "stepwise", None

    def __init__(self) -> None:
        self.defects: list[tuple[str, dict]] = []

    def propose(self, messages, schema, context, options) -> Answer:
        p = stepwise(context.spec.number, context.plant, context.requirements, context.attempts)
        parsed = {"design": p.design, "parameter": p.parameter}
        why = rejection(parsed, context, True, messages[-1]["content"]) or {}
        why.pop("repeats", None)  # `keep` repeats a design on purpose; the teacher is never resampled
        if why:
            self.defects.append((p.design, why))
        return Answer(json.dumps(parsed), parsed)


def test_the_teacher_passes_every_check_of_its_own_steps() -> None:
    tasks = [t for ts in generate(1012, 3).values() for t in ts]
    tasks += [t for ts in training_tasks(1012, 2).values() for t in ts]
    tasks += [t for ts in tuning_tasks(1012, 2).values() for t in ts]  # the pole-zero steps among them
    teacher = Checked()
    for t in tasks:
        run_design(t.plant, t.requirements, teacher, options=LoopOptions(protocol="paper", compact=True))
    assert len(tasks) > 40 and teacher.defects == []


def test_a_knob_the_steps_do_not_give_is_named() -> None:
    pair = ("omega_L", "beta_b")
    assert mismatches("slow: 2*480 = 960", [960, 480], [480, 48], pair) == ["beta_b 480 where the steps give 48"]
    assert mismatches("slow: 2*480 = 960", [960, 48], [480, 48], pair) == []
    assert mismatches("PM short: beta_b 2*48 = 96; slow: 2*480 = 960", [960, 48], [480, 48], pair) == [
        "beta_b 48 where the steps give 96"]
    assert mismatches("start: 12/0.09 = 130; beta_b 3", [130, 3], None, pair) == []
    assert claimed("unstable twice: pure integral, beta_b 0, beta_l 1", NAMES) == {1: 0.0, 2: 1.0}


def test_an_operand_from_nowhere_is_named_at_the_precision_it_is_written() -> None:
    prompt = "Need: stable, PM >= 86.24 deg, Ts in [0.0001881, 0.08994] s\nBy omega_L: 120 ok, 240 slow"
    assert ungrounded("start: 12/0.09 = 130; beta_b 3", prompt, STEP_CONSTANTS) == []
    assert ungrounded("start: 12/0.1 = 120; beta_b 3", prompt, STEP_CONSTANTS) == ["0.1"]
    assert ungrounded("between 120 and 240: 120+240 = 360; /2 = 180", prompt, STEP_CONSTANTS) == []
    assert ungrounded("between 130 and 240: 130+240 = 370; /2 = 185", prompt, STEP_CONSTANTS) == ["130"]
    assert ungrounded("PM short: 0.7*240 = 170", prompt, STEP_CONSTANTS) == []


def test_a_crossover_moved_against_the_last_verdict_is_named_and_resampled() -> None:
    # an unstable loop reads as too fast around a stable plant, too slow around an unstable one
    assert wrong_way("unstable: 2*8 = 16", 16.0, [(4.0, 1), (8.0, -1)]) == [
        "omega_L 16 above 8, whose loop calls for a lower one"]
    assert wrong_way("unstable: 8/2 = 4", 4.0, [(8.0, 1)]) == ["omega_L 4 below 8, whose loop calls for a higher one"]
    assert wrong_way("unstable: 8/2 = 4", 4.0, [(8.0, -1)]) == []
    assert wrong_way("PM short: beta_l 2*3 = 6", 8.0, [(8.0, 0)]) == []  # kept, or the window holds
    assert wrong_way("start again: 12/6 = 2; beta_b 3", 2.0, [(8.0, 1)]) == []
    assert wrong_way("between 15.2 and 15.5: 15.2+15.5 = 30.7; /2 = 15", 15.0, [(15.2, 1)]) == []  # a bracket
    assert wrong_way("slow: 2*8 = 16", 16.0, []) == []

    g = parse_plant("100/(s^3 + 4s^2 + 29s + 50)")  # stable, three poles: high crossovers go unstable
    req = Requirements(45, 0.5, 6.0)
    unstable = run_design(g, req, _Scripted([("I try 8 rad/s", [8.0, 3.0, 3.0])]),
                          options=LoopOptions(protocol="paper", compact=True, max_iter=1)).attempts
    assert not unstable[0].performance.stable
    context = DesignContext(AGENTS[g.agent], g, req, tuple(unstable))
    doubled = {"design": "unstable: 2*8 = 16", "parameter": [16.0, 3.0, 3.0]}
    assert rejection(doubled, context, True) == {"wrong_way": ["omega_L 16 above 8, whose loop calls for a lower one"]}
    assert rejection({"design": "unstable: 8/2 = 4", "parameter": [4.0, 3.0, 3.0]}, context, True) is None
    assert rejection({"design": "I try 16 rad/s", "parameter": [16.0, 3.0, 3.0]}, context, True) is None  # prose


class _Scripted:
    """Answers from a list, one per call; resampled like a model."""

    backend, model, adapter, samples = "scripted", "scripted", None, True

    def __init__(self, answers) -> None:
        self.answers = list(answers)

    def propose(self, messages, schema, context, options) -> Answer:
        design, knobs = self.answers.pop(0)
        parsed = {"design": design, "parameter": knobs}
        return Answer(json.dumps(parsed), parsed)

def test_prose_is_not_judged_by_the_steps_and_a_slip_in_steps_is_resampled() -> None:
    prose = step_defects("Raise the crossover to 960 and keep beta_b near 480", [960, 480], [480, 48], "",
                         AGENTS[2].knob_names, STEP_WORDS, STEP_CONSTANTS)
    assert prose == {}

    g, req = parse_plant("0.585/(s-14.8)"), Requirements(89.9, 0.0002, 0.09)  # a PM no design reaches
    copying = _Scripted([("start: 12/0.09 = 130; beta_b 3", [130.0, 3.0]),
                       ("slow: 2*130 = 260", [260.0, 130.0]),  # beta_b copied from the crossover
                       ("slow: 2*130 = 260", [260.0, 3.0])])
    result = run_design(g, req, copying, options=LoopOptions(protocol="paper", compact=True, max_iter=2))
    assert result.resamples == 1 and [a.parameter for a in result.attempts] == [[130.0, 3.0], [260.0, 3.0]]


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=120), st.lists(st.floats(0, 1e4), min_size=3, max_size=3),
       st.none() | st.lists(st.floats(0, 1e4), min_size=3, max_size=3), st.text(max_size=80))
def test_any_text_is_read_without_error(text, values, last, prompt) -> None:
    found = step_defects(text, values, last, prompt, NAMES, STEP_WORDS, STEP_CONSTANTS, [(values[0] * 2, 1)])
    assert set(found) <= {"mismatches", "ungrounded", "wrong_way"} and all(found.values())
    assert all(s in text for s in ungrounded(text, prompt, STEP_CONSTANTS))


def test_a_first_design_context_needs_no_memory() -> None:
    g = parse_plant("5/(s+2)")
    context = DesignContext(AGENTS[1], g, Requirements(60, 0.5, 3.0), ())
    answer = {"design": "start: 12/3 = 4; beta_b 3", "parameter": [4.0, 3.0]}
    assert rejection(answer, context, True, "Need: stable, PM >= 60 deg, Ts in [0.5, 3] s") is None
    assert rejection({**answer, "design": "start: 12/5 = 2.4; beta_b 3", "parameter": [2.4, 3.0]}, context, True,
                     "Need: stable, PM >= 60 deg, Ts in [0.5, 3] s") == {"ungrounded": ["5"]}
