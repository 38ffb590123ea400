"""ControlEval methods: baseline prompts and examples, one-call baselines, rows, option checks."""

import json
import re

import pytest

from controlagent.agents.loop import Answer
from controlagent.control.evaluator import measure
from controlagent.control.loopshape import Controller
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements, assess
from controleval.generate import generate
from controleval.methods import (METHODS, MethodError, Row, RunConfig, Solver, baseline_messages,
                                 coefficient_schema, examples, get_method)
from controleval.tasks import TASK_TYPES

REQ = re.compile(r"phase margin >= ([\d.e+-]+) deg, settling time \(2%\) between ([\d.e+-]+) s and ([\d.e+-]+) s"
                 r", steady-state error <= ([\d.e+-]+)$")
AGENT = {"first_order_stable": 1, "first_order_unstable": 2, "second_order_stable": 3, "second_order_unstable": 4,
         "first_order_w_delay": 5, "higher_order": 6}


@pytest.fixture(scope="module")
def tasks():
    return generate(0, n=2)


@pytest.mark.parametrize("task_type", TASK_TYPES)
def test_every_few_shot_example_is_a_correct_solution(task_type):
    shown = examples(task_type)
    assert len(shown) == 2
    for ex in shown:
        pm, lo, hi, sse = (float(x) for x in REQ.search(ex.requirements).groups())
        req = Requirements(pm, lo, hi, sse)
        plant = parse_plant(ex.plant)
        assert req.describe() == ex.requirements and str(plant) == ex.plant
        assert plant.agent == AGENT[re.sub(r"_(fast|moderate|slow)$", "", task_type)]
        result = assess(measure(plant, Controller.from_coeffs(ex.num, ex.den)), req)
        assert result.success, f"{task_type}: {ex.plant}: {result.feedback()}"


def test_baseline_prompts_carry_the_task_and_the_right_examples(tasks):
    task = tasks["first_order_unstable"][0]
    zero = baseline_messages(get_method("zero-shot"), task)
    assert zero[0]["role"] == "system" and str(task.plant) in zero[1]["content"]
    assert task.requirements.describe() in zero[1]["content"] and "Example" not in zero[1]["content"]
    assert '"reasoning"' not in zero[1]["content"]
    few = baseline_messages(get_method("few-shot-cot"), task)[1]["content"]
    assert few.count("Example ") == 2 and "(4)/(s - 2)" in few and '{"reasoning": "The pole at +2' in few
    plain = baseline_messages(get_method("few-shot"), task)[1]["content"]
    assert plain.count("Example ") == 2 and '"reasoning"' not in plain.split("Now design")[0]
    assert list(coefficient_schema(True)["properties"]) == ["reasoning", "num", "den"]
    assert coefficient_schema(False)["required"] == ["num", "den"]


class Scripted:
    """A proposer replaying one fixed answer."""

    backend, model, adapter = "scripted", "script", None

    def __init__(self, parsed):
        self.parsed, self.seen = parsed, []

    def propose(self, messages, schema, context, options):
        self.seen.append((messages, schema))
        return Answer(json.dumps(self.parsed), self.parsed, None, 50, 10, 0.01)


def test_one_call_baseline_measures_the_given_coefficients(tasks, tmp_path):
    task = tasks["first_order_stable_moderate"][0]
    solver = Solver(RunConfig("pidtune"))            # no backend; swap in the scripted proposer
    solver.method = get_method("zero-shot-cot")
    ex = examples("first_order_stable_moderate")[0]
    solver.proposer = Scripted({"reasoning": "cancel the pole", "num": ex.num, "den": ex.den})
    trace = tmp_path / "t.jsonl"
    row = solver.solve(task, 0, trace)
    assert row.iterations == 1 and row.controller == {"num": ex.num, "den": [1.0, 0.0]}
    assert row.tokens == {"prompt": 50, "completion": 10} and row.metrics["stable"]
    records = [json.loads(line) for line in trace.read_text().splitlines()]
    assert [r["kind"] for r in records] == ["task", "iteration", "final"]
    assert records[1]["messages"][1]["content"].startswith("Design a controller")
    assert not list(tmp_path.glob("*.part"))


def test_broken_coefficients_fail_cleanly(tasks):
    solver = Solver(RunConfig("pidtune"))
    solver.method = get_method("zero-shot")
    solver.proposer = Scripted({"num": [1, 2, 3], "den": [1]})
    row = solver.solve(tasks["first_order_stable_fast"][0], 0)
    assert not row.success and row.controller is None and "improper" in row.reason


def test_pidtune_row_records_gains_and_draws(tasks):
    row = Solver(RunConfig("pidtune")).solve(tasks["first_order_stable_moderate"][0], 0)
    assert set(row.parameters) == {"Kp", "Ki", "Kd", "Tf", "wc", "C", "Ts"}
    assert row.parameters["wc"] == pytest.approx(row.parameters["C"] / row.parameters["Ts"])
    assert row.success_gm <= row.success
    again = Row.from_json(json.loads(json.dumps(row.to_json())))
    assert again == row


@pytest.mark.parametrize("config, message", [
    (RunConfig("nope"), "unknown method 'nope'"),
    (RunConfig("pidtune", model="x"), "uses no language model; drop --model"),
    (RunConfig("expert", backend="openai", base_url="u"), "drop --backend, --base-url"),
    (RunConfig("controlagent", backend="expert"), "use --method expert"),
    (RunConfig("controlagent", max_iter=0), "--max-iter must be within [1, 1000]"),
])
def test_bad_method_options_are_refused(config, message):
    with pytest.raises(MethodError, match=re.escape(message)):
        config.check()


def test_ablations_flip_exactly_one_switch():
    base = METHODS["controlagent"].switches
    flips = {"no-iteration": "iterate", "no-instruction": "instruction", "no-python": "python_agent",
             "no-feedback": "feedback"}
    for name, switch in flips.items():
        s = METHODS[name].switches
        assert getattr(s, switch) is False
        assert all(getattr(s, k) == getattr(base, k) for k in flips.values() if k != switch)
