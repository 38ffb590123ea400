"""The design loop with a scripted proposer: memory, feedback, budget, garbage answers."""

import json


from controlagent.agents.loop import Answer, LoopOptions, build_messages, run_design
from controlagent.agents.specs import AGENTS
from controlagent.agents.memory import DesignMemory
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements
from controlagent.outputs.trace_file import TraceWriter, read_trace

DEMO = parse_plant("19.95/(s+0.3897)")
REQ = Requirements(71.54, 0.005, 3.726, 1e-4)


class Scripted:
    """Replays fixed answers and records the prompts it was shown."""

    backend, model, adapter = "scripted", "script", None

    def __init__(self, answers):
        self.answers = list(answers)
        self.prompts = []

    def propose(self, messages, schema, context, options):
        self.prompts.append(messages)
        item = self.answers.pop(0)
        if isinstance(item, str):
            return Answer(item, None, "invalid JSON")
        return Answer(json.dumps(item), item, None, 100, 20, 0.01)


def ans(*p, design="try"):
    return {"design": design, "parameter": list(p)}


def test_memory_and_feedback_after_each_failure_kind():
    script = Scripted([
        ans(0.5, 3.16, design="slow start"),     # too slow
        ans(40.0, 0.1, design="aggressive"),      # too fast and PM short
        "garbage {",                              # unparsable
        ans(-1.0, 3.0),                           # out of bounds
        ans(3.0, 3.16, design="balanced"),        # success
    ])
    result = run_design(DEMO, REQ, script)
    assert result.success and result.iterations == 5
    p = [m[1]["content"] for m in script.prompts]
    assert "No design has been tried yet." in p[0]
    assert "#1 omega_L=0.5, beta_b=3.16" in p[1] and "longer than the allowed 3.726 s" in p[1]
    assert "shorter than the allowed minimum 0.005 s" not in p[2]
    assert "short of the required 71.54 deg" in p[2] or "shorter than the allowed" in p[2]
    assert "not usable JSON" in p[3] and "#3 no parameters -> rejected" in p[3]
    assert "omega_L = -1 is below its bound > 0" in p[4]
    assert all(m[0]["content"].startswith("You are a control engineer designing a PI") for m in script.prompts)
    assert result.best.parameter == [3.0, 3.16]


def test_budget_exhaustion_returns_best_failed_design_with_reason():
    script = Scripted([ans(0.5, 3.16), ans(1.0, 3.16), ans(0.2, 3.16)] + [ans(0.3, 3.16)] * 7)
    result = run_design(DEMO, REQ, script, options=LoopOptions(patience=0))
    assert not result.success and result.iterations == AGENTS[1].budget == 10
    assert result.best.parameter == [1.0, 3.16]
    assert "budget of 10 iteration(s) spent" in result.reason and "longer than the allowed" in result.reason


def test_a_loop_without_progress_stops_early_with_its_best_design():
    script = Scripted([ans(0.5, 3.16), ans(1.0, 3.16), ans(0.2, 3.16)] + [ans(0.3, 3.16)] * 7)
    result = run_design(DEMO, REQ, script, options=LoopOptions(patience=4))
    assert not result.success and result.iterations == 2 + 4  # the best came at 2; four designs found nothing better
    assert result.best.parameter == [1.0, 3.16]
    assert result.reason.startswith("stopped early at iteration 6 of 10: no better design in the last 4 iterations;")
    assert "best stable design" in result.reason and "longer than the allowed" in result.reason


def test_a_loop_that_keeps_improving_keeps_its_budget():
    steps = [0.3 + 0.08 * k for k in range(9)]  # slow designs, each settling faster than the one before
    result = run_design(DEMO, REQ, Scripted([ans(w, 3.16) for w in steps] + [ans(3.0, 3.16)]),
                        options=LoopOptions(patience=1))
    assert result.success and result.iterations == 10


class Refused(Scripted):
    """Answers that repeat its first design: every one is asked again, to the limit."""

    samples = True


def test_a_loop_whose_answers_are_all_refused_stops_early():
    from controlagent.agents.loop import MAX_RESAMPLES

    per_iteration = 1 + MAX_RESAMPLES
    script = Refused([ans(0.5, 3.16)] + [ans(0.5, 3.16)] * (per_iteration * 9))
    result = run_design(DEMO, REQ, script, options=LoopOptions(patience=0, refused=3))
    assert result.iterations == 1 + 3 and result.resamples == 3 * MAX_RESAMPLES
    assert "every answer of the last 3 iterations was asked again to the limit" in result.reason
    assert len(script.prompts) == 1 + 3 * per_iteration


def test_garbage_only_is_survived():
    result = run_design(DEMO, REQ, Scripted(["x"] * 3), options=LoopOptions(max_iter=3))
    assert not result.success and result.best is None and result.iterations == 3
    assert "no usable design" in result.reason


def test_ablation_switches_shape_the_prompt():
    spec, mem = AGENTS[1], DesignMemory(AGENTS[1].knob_names)
    full = build_messages(spec, DEMO, REQ, mem, LoopOptions())
    bare = build_messages(spec, DEMO, REQ, mem, LoopOptions(instruction=False))
    compact = build_messages(spec, DEMO, REQ, mem, LoopOptions(compact=True))
    coeffs = build_messages(spec, DEMO, REQ, mem, LoopOptions(python_agent=False))
    assert len(compact[0]["content"]) < len(full[0]["content"]) / 3
    assert "omega_L" not in bare[0]["content"]
    assert '"num"' in coeffs[1]["content"]
    one = run_design(DEMO, REQ, Scripted([ans(0.5, 3.16)]), options=LoopOptions(iterate=False))
    assert one.iterations == 1
    nofb = Scripted([ans(0.5, 3.16), ans(3.0, 3.16)])
    run_design(DEMO, REQ, nofb, options=LoopOptions(feedback=False))
    assert "#1 omega_L=0.5" in nofb.prompts[1][1]["content"]
    assert "What the last design got wrong" not in nofb.prompts[1][1]["content"]


def test_no_python_agent_takes_coefficients():
    script = Scripted([{"design": "PI by hand", "num": [0.1446, 0.1373], "den": [1, 0]}])
    result = run_design(DEMO, REQ, script, options=LoopOptions(python_agent=False))
    assert result.success and result.to_dict()["controller"]["den"] == [1.0, 0.0]


def test_trace_records_every_iteration_and_the_final(tmp_path):
    path = tmp_path / "trace.jsonl"
    with TraceWriter(path) as tw:
        run_design(DEMO, REQ, Scripted([ans(0.5, 3.16), "bad", ans(3.0, 3.16)]), trace=tw, task="demo")
    recs = list(read_trace(path))
    assert [r["kind"] for r in recs] == ["iteration"] * 3 + ["final"]
    assert recs[0]["messages"][0]["role"] == "system" and recs[0]["metrics"]["stable"] is True
    assert recs[1]["error"] and recs[1]["controller"] is None
    assert recs[-1]["success"] and recs[-1]["iterations"] == 3
    with path.open("a") as fh:
        fh.write('{"trace_version": 1, "kind": "iter')
    assert len(list(read_trace(path))) == 4


class StubChat:
    """A chat backend stand-in that always routes to one agent."""

    name, model_id = "stub", "stub"

    def __init__(self, agent):
        self.agent = agent

    def chat(self, messages, schema=None, **kw):
        from types import SimpleNamespace
        assert "specialists" in messages[0]["content"] and "19.95" in messages[1]["content"]
        return SimpleNamespace(parsed={"summary": "s", "analysis": "a", "agent": self.agent})


def test_router_cross_checks_the_llm_against_the_computed_class():
    from controlagent.agents.router import route

    agreed = route(DEMO, REQ, StubChat(1))
    assert agreed.agent == 1 and agreed.agreed and agreed.llm_agent == 1
    wrong = route(DEMO, REQ, StubChat(4))
    assert wrong.agent == 1 and wrong.llm_agent == 4 and not wrong.agreed
    trusted = route(DEMO, REQ, StubChat(4), trust_llm=True)
    assert trusted.agent == 4 and trusted.computed_agent == 1
    computed = route(parse_plant("8.79*exp(-0.14s)/(s+4)"), REQ)
    assert computed.agent == 5 and "delay 0.14 s" in computed.analysis


class Sampling(Scripted):
    """A scripted proposer that says it samples, so the loop resamples its repeated designs."""

    samples = True

    def propose(self, messages, schema, context, options):
        self.options = getattr(self, "options", []) + [options]
        return super().propose(messages, schema, context, options)


def test_a_repeated_design_is_resampled_not_measured_again(tmp_path):
    script = Sampling([ans(0.5, 3.16), ans(0.5, 3.16), ans(0.5, 3.1601), ans(3.0, 3.16)])
    path = tmp_path / "trace.jsonl"
    with TraceWriter(path) as tw:
        result = run_design(DEMO, REQ, script, options=LoopOptions(seed=5, temperature=0.2), trace=tw, task="t")
    assert result.success and result.iterations == 2 and result.resamples == 2
    assert [a.parameter for a in result.attempts] == [[0.5, 3.16], [3.0, 3.16]]
    assert result.prompt_tokens == 4 * 100  # every call counts, measured or not
    assert script.prompts[1] == script.prompts[2] == script.prompts[3]  # the same prompt, sampled again
    assert [o.seed for o in script.options] == [5, 5, 5 + 7919, 5 + 2 * 7919]
    assert script.options[2].temperature >= 0.8 and script.options[1].temperature == 0.2
    recs = list(read_trace(path))
    assert [r["kind"] for r in recs] == ["iteration", "resample", "resample", "iteration", "final"]
    assert recs[1]["repeats"] == 1 and recs[-1]["resamples"] == 2
    assert result.to_dict()["resamples"] == 2


def test_a_wrong_written_step_is_resampled_in_the_paper_protocol_only(tmp_path):
    answers = [ans(0.5, 3.16, design="slow: 2*0.25 = 0.9"), ans(3.0, 3.16, design="slow: 2*1.5 = 3")]
    path = tmp_path / "trace.jsonl"
    with TraceWriter(path) as tw:
        result = run_design(DEMO, REQ, Sampling(answers), options=LoopOptions(protocol="paper"), trace=tw, task="t")
    assert result.success and result.iterations == 1 and result.resamples == 1
    recs = list(read_trace(path))
    assert [r["kind"] for r in recs] == ["resample", "iteration", "final"]
    assert recs[0]["slips"] == ["2*0.25 = 0.9"] and recs[0]["repeats"] is None
    assisted = run_design(DEMO, REQ, Sampling(answers), options=LoopOptions(protocol="assisted"))
    assert assisted.resamples == 0 and assisted.attempts[0].parameter == [0.5, 3.16]
    right = run_design(DEMO, REQ, Sampling([ans(3.0, 3.16, design="slow: 2*1.5 = 3")]),
                       options=LoopOptions(protocol="paper"))
    assert right.resamples == 0 and right.success


def test_a_knob_out_of_bounds_or_a_false_bracket_is_resampled_in_the_paper_protocol_only(tmp_path):
    answers = [ans(0.5, 3.16), ans(1.0, 3.16), ans(0.75, 3.16, design="between 0.5 and 1: 0.5+1 = 1.5; /2 = 0.75"),
               ans(3.0, 300.0, design="slow: 2*1.5 = 3"), ans(3.0, 3.16, design="slow: 2*1.5 = 3")]
    path = tmp_path / "trace.jsonl"
    with TraceWriter(path) as tw:  # 0.5 and 1 are both slow: no bracket; beta_b 300 is above its bound
        result = run_design(DEMO, REQ, Sampling(answers), options=LoopOptions(protocol="paper"), trace=tw, task="t")
    assert result.success and result.iterations == 3 and result.resamples == 2
    assert [a.parameter for a in result.attempts] == [[0.5, 3.16], [1.0, 3.16], [3.0, 3.16]]
    recs = [r for r in read_trace(path) if r["kind"] == "resample"]
    assert recs[0]["brackets"] == ["between 0.5 and 1"] and recs[0]["bounds"] == []
    assert recs[1]["bounds"] == ["beta_b = 300 is above its bound <= 100"] and recs[1]["brackets"] == []
    assisted = run_design(DEMO, REQ, Sampling(answers), options=LoopOptions(protocol="assisted"))
    assert assisted.resamples == 0 and assisted.attempts[2].parameter == [0.75, 3.16]
    assert "above its bound" in assisted.attempts[3].error  # measured as written: an iteration spent


def test_resampling_gives_up_after_its_limit_and_rules_are_never_resampled():
    stuck = Sampling([ans(0.5, 3.16)] * 4 + [ans(3.0, 3.16)])
    result = run_design(DEMO, REQ, stuck)
    assert result.resamples == 2 and [a.parameter for a in result.attempts][:2] == [[0.5, 3.16]] * 2
    rule = Scripted([ans(0.5, 3.16), ans(0.5, 3.16), ans(3.0, 3.16)])  # no `samples`: asked once per iteration
    result = run_design(DEMO, REQ, rule)
    assert result.resamples == 0 and result.iterations == 3


def test_no_unstable_loop_is_offered_as_the_closest_design():
    unstable = parse_plant("3/(s-1)")
    req = Requirements(60, 0.2, 2.0, 1e-4)
    only_unstable = run_design(unstable, req, Scripted([ans(0.1, 3.0), ans(0.2, 3.0)]), options=LoopOptions(max_iter=2))
    assert all(not a.performance.stable for a in only_unstable.attempts)
    assert only_unstable.best is None and not only_unstable.success
    assert "no stable design found in 2 iteration(s)" in only_unstable.reason
    assert only_unstable.to_dict()["controller"] is None
    mixed = run_design(unstable, req, Scripted([ans(0.1, 3.0), ans(2.5, 3.0), ans(0.2, 3.0)]),
                       options=LoopOptions(max_iter=3))
    assert mixed.best.parameter == [2.5, 3.0] and mixed.best.performance.stable
    assert "best stable design" in mixed.reason
