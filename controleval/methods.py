"""The methods ControlEval compares, and the row each one produces for one task and trial.

* ``controlagent``: the design loop with a language model (any backend, model, adapter);
* ``expert``: the rule-based expert engineer through the same loop (no LLM);
* ``stepwise``, ``hand-rule``: the paper-protocol teacher and the crude floor
  (:mod:`controlagent.agents.rules`), through the same loop; these three are the rule
  backends of the one registry (:func:`controlagent.llm.factory.register_backend`), and
  each is a method of its own here;
* ``no-iteration``, ``no-instruction``, ``no-python``, ``no-feedback``: the paper's
  ablations, i.e. the loop with one :class:`~controlagent.agents.loop.LoopOptions` switch off;
* ``zero-shot``, ``zero-shot-cot``, ``few-shot``, ``few-shot-cot``: one LLM call that must
  return the coefficients of ``K(s)``, measured by Python (few-shot prompts show two
  solved tasks of the task's own type, CoT prompts ask for the reasoning first);
* ``pidtune``: our frequency-domain PID tuner (:mod:`controleval.pidtune`);
* ``simc``: the SIMC PI/PID rules in the loop-shaping family (:mod:`controleval.simc`).

A :class:`Solver` is built once per worker from a picklable :class:`RunConfig` and turns
``(Task, trial)`` into a :class:`Row`, writing the design trace on the way.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controlagent.agents import templates
from controlagent.agents.loop import (Answer, DesignContext, DesignResult, LoopOptions, realise, run_design,
                                      trace_iteration)
from controlagent.agents.proposers import PROPOSERS, proposer_kind, protocol_proposer
from controlagent.agents.specs import AGENTS
from controlagent.control.evaluator import measure
from controlagent.errors import ControlAgentError
from controlagent.catalog.limits import MAX_ITERATIONS
from controlagent.llm.base import check_sampling
from controlagent.llm.factory import backend_info
from controlagent.agents.memory import Attempt
from controlagent.protocols import ASSISTED, BY_NAME, DEFAULT, NO_LLM, PAPER, check_protocol
from controlagent.control.requirements import assess
from controlagent.outputs.trace_file import TraceWriter
from controlagent.arguments import finite_number
from controleval import pidtune, simc
from controleval.tasks import Task

#: Trace records this module adds before the loop's own: ``"task"`` (what was asked).
TASK_RECORD = "task"


class MethodError(ControlAgentError):
    """An unknown method, or options that do not fit the method."""


@dataclass(frozen=True)
class Method:
    """One way of solving a task: the loop with switches, a single LLM call, or the tuner."""

    name: str
    kind: str
    summary: str
    switches: LoopOptions = LoopOptions()
    few_shot: bool = False
    cot: bool = False
    llm: bool = True
    proposer: str | None = None  # a fixed proposer kind (controlagent.agents.proposers.PROPOSERS), else --backend
    protocols: tuple[str, ...] = (ASSISTED.name, PAPER.name)  # those it runs in, its default first; () sends no prompt

    @property
    def default_protocol(self) -> str:
        """The protocol it runs in when none is named; :data:`~controlagent.protocols.NO_LLM` without a prompt."""
        return self.protocols[0] if self.protocols else NO_LLM


PAPER_ONLY = (PAPER.name,)


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("controlagent", "loop", "iterative agent loop with a language model"),
    *(Method(name, "loop", backend_info(name).summary, llm=False, proposer=name,
             protocols=tuple(sorted(kind.protocols, key=lambda p: p != DEFAULT.name)))  # the default protocol first
      for name, kind in PROPOSERS.items() if kind.rule),  # the registered rules: expert, stepwise, hand-rule
    Method("no-iteration", "loop", "agent loop stopped after its first design", LoopOptions(iterate=False)),
    Method("no-instruction", "loop", "agent loop without the design instruction", LoopOptions(instruction=False)),
    Method("no-python", "loop", "agent loop where the LLM computes K(s) itself", LoopOptions(python_agent=False)),
    Method("no-feedback", "loop", "agent loop with memory but no failure messages", LoopOptions(feedback=False)),
    Method("zero-shot", "oneshot", "one call asking for the coefficients of K(s)", protocols=PAPER_ONLY),
    Method("zero-shot-cot", "oneshot", "one call, reasoning first, then the coefficients", cot=True,
           protocols=PAPER_ONLY),
    Method("few-shot", "oneshot", "one call with two solved tasks of the same type", few_shot=True,
           protocols=PAPER_ONLY),
    Method("few-shot-cot", "oneshot", "one call with two solved tasks and their reasoning", few_shot=True,
           cot=True, protocols=PAPER_ONLY),
    Method("pidtune", "pidtune", "frequency-domain PID tuner given the phase margin and a crossover", llm=False,
           protocols=()),  # no prompt: neither protocol applies
    Method("simc", "simc", "SIMC PI/PID (half rule, tau_c = delay, detuned for the phase margin)", llm=False,
           protocols=()),
)}


def get_method(name: str) -> Method:
    """The method called ``name``; a :class:`MethodError` naming the known ones otherwise."""
    try:
        return METHODS[name]
    except KeyError:
        raise MethodError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}") from None


@dataclass(frozen=True)
class RunConfig:
    """What a worker needs to build its solver; picklable, and free of secrets.

    ``api_key_env`` is the *name* of the variable holding a key, never the key.
    """

    method: str
    backend: str | None = None
    model: str | None = None
    adapter: str | None = None
    base_url: str | None = None
    api_key_env: str | None = None
    max_iter: int | None = None
    seed: int = 0
    temperature: float | None = None
    max_tokens: int | None = None
    compact: bool = False
    n_threads: int | None = None
    perturb: float = 0.0
    protocol: str | None = None  # None: the method's default (:attr:`Method.protocols`)

    @property
    def run_protocol(self) -> str:
        """The protocol this run uses: the one asked for, else the method's default."""
        return self.protocol or get_method(self.method).default_protocol

    def check(self) -> Method:
        """The method, after refusing options that do not fit it (LLM options, protocol)."""
        method = get_method(self.method)
        if self.protocol is not None:
            check_protocol(self.protocol)
            if not method.protocols:
                raise MethodError(f"method {method.name!r} sends no prompt; drop --protocol")
            if self.protocol not in method.protocols:
                raise MethodError(f"method {method.name!r} runs only in the {' or '.join(method.protocols)} "
                                  f"protocol, not {self.protocol!r}")
        own = [m.name for m in METHODS.values() if m.proposer and m.proposer == (self.backend or "").lower()]
        if own:
            raise MethodError(f"{self.backend} is a method of its own: use --method {own[0]}, without --backend")
        if not method.llm:
            given = [f"--{k.replace('_', '-')}" for k in ("backend", "model", "adapter", "base_url", "api_key_env",
                                                          "temperature", "max_tokens")
                     if getattr(self, k) is not None]
            if given:
                raise MethodError(f"method {method.name!r} uses no language model; drop {', '.join(given)}")
        if self.perturb and (method.proposer is None or "perturb" not in PROPOSERS[method.proposer].options):
            teachers = [m.name for m in METHODS.values() if m.proposer and "perturb" in PROPOSERS[m.proposer].options]
            raise MethodError(f"perturbed first answers are a teacher option of --method {', '.join(teachers)}")
        if self.max_iter is not None and not 1 <= self.max_iter <= MAX_ITERATIONS:
            raise MethodError(f"--max-iter must be within [1, {MAX_ITERATIONS}], got {self.max_iter}")
        check_sampling(self.temperature, self.seed, self.max_tokens)
        return method


@dataclass
class Row:
    """One line of ``results.jsonl``: the outcome of one method on one task in one trial."""

    type: str
    id: int
    trial: int
    method: str
    agent: int
    success: bool
    success_gm: bool
    iterations: int
    parameters: dict[str, float] | None
    controller: dict[str, list[float]] | None
    metrics: dict[str, Any] | None
    verdicts: dict[str, Any] | None
    reason: str
    tokens: dict[str, int] = field(default_factory=lambda: {"prompt": 0, "completion": 0})
    seconds: float = 0.0
    protocol: str = DEFAULT.name  # rows written before protocols existed were assisted runs
    resamples: int = 0  # model calls whose answer repeated a measured design (rows before: 0)

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.type, self.id, self.trial)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "Row":
        """A row from its JSON object, every field's type and range checked (ValueError names the field).

        ``results.jsonl`` is data from outside: a ``"success": "false"`` string, a NaN
        seconds count or a null key must be refused, not counted.
        """
        if not isinstance(data, dict):
            raise ValueError(f"a row must be a JSON object, not {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in data.items() if k in names}
        _check_row(values)
        return cls(**values)


#: Largest token count and seconds a stored row may report.
_MAX_ROW_NUMBER = 2.0 ** 53


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_row(values: dict[str, Any]) -> None:
    """Refuse a stored row with a missing or mistyped field (ValueError naming the field)."""
    def bad(name: str, what: str) -> None:
        raise ValueError(f"field {name!r} must be {what}, got {json.dumps(values.get(name))[:60]}")

    for name in ("type", "id", "trial", "method", "agent", "success", "success_gm", "iterations", "parameters",
                 "controller", "metrics", "verdicts", "reason"):
        if name not in values:
            raise ValueError(f"field {name!r} is missing")
    for name in ("type", "method", "reason", "protocol"):
        if name in values and not isinstance(values[name], str):
            bad(name, "a string")
    if not values["type"]:
        bad("type", "a task type")
    for name, low, high in (("id", -2**53, 2**53), ("trial", 0, 2**31), ("agent", 0, 6),
                            ("iterations", 0, MAX_ITERATIONS)):
        if not (_is_int(values[name]) and low <= values[name] <= high):
            bad(name, f"a whole number within [{low}, {high}]")
    for name in ("success", "success_gm"):
        if not isinstance(values[name], bool):
            bad(name, "true or false")
    if "seconds" in values and not (finite_number(values["seconds"]) and 0 <= values["seconds"] <= _MAX_ROW_NUMBER):
        bad("seconds", "a finite number of seconds, at least 0")
    if "tokens" in values:
        tokens = values["tokens"]
        if not (isinstance(tokens, dict) and all(isinstance(k, str) and _is_int(v) and 0 <= v <= _MAX_ROW_NUMBER
                                                 for k, v in tokens.items())):
            bad("tokens", "an object of whole token counts")
    parameters = values["parameters"]
    if parameters is not None and not (isinstance(parameters, dict) and all(
            isinstance(k, str) and finite_number(v) for k, v in parameters.items())):
        bad("parameters", "null or an object of finite numbers")
    controller = values["controller"]
    if controller is not None and not (isinstance(controller, dict) and all(
            isinstance(controller.get(k), list) and all(finite_number(c) for c in controller[k])
            for k in ("num", "den"))):
        bad("controller", "null or {num: [...], den: [...]} of finite numbers")
    for name in ("metrics", "verdicts"):
        if values[name] is not None and not isinstance(values[name], dict):
            bad(name, "null or an object")


def trial_seed(seed: int, trial: int) -> int:
    """The sampling seed of one trial (distinct across runs with nearby seeds)."""
    return (seed * 1_000_003 + trial) % (2 ** 31)


@dataclass(frozen=True)
class Example:
    """A solved task shown in a few-shot prompt."""

    plant: str
    requirements: str
    reasoning: str
    num: list[float]
    den: list[float]


def examples(task_type: str) -> list[Example]:
    """The two solved tasks of ``prompts/baselines/examples_<type>.txt``."""
    text = templates.load(f"baselines/examples_{task_type}.txt")
    out = []
    for block in (b for b in text.split("\n\n") if b.strip()):
        fields = dict(line.split(": ", 1) for line in block.strip().splitlines())
        answer = json.loads(fields["Answer"])
        out.append(Example(fields["Plant"].removeprefix("G(s) = "), fields["Requirements"], fields["Reasoning"],
                           answer["num"], answer["den"]))
    return out


def coefficient_schema(cot: bool) -> dict[str, Any]:
    """JSON schema of a baseline answer: optional reasoning, then K(s) coefficients."""
    coeffs = {"type": "array", "items": {"type": "number", "minimum": -1e6, "maximum": 1e6},
              "minItems": 1, "maxItems": 6}
    props: dict[str, Any] = {"reasoning": {"type": "string", "maxLength": 800}} if cot else {}
    props.update(num=coeffs, den=coeffs)
    return {"type": "object", "properties": props, "required": list(props)}


def baseline_messages(method: Method, task: Task) -> list[dict[str, str]]:
    """The chat of a one-call baseline for ``task``."""
    fmt = templates.load("baselines/answer_cot.txt" if method.cot else "baselines/answer_plain.txt")
    values = {"plant": str(task.plant), "requirements": task.requirements.describe(), "format": fmt}
    name = ("few_shot" if method.few_shot else "zero_shot") + ("_cot" if method.cot else "")
    if method.few_shot:
        shown = []
        for i, ex in enumerate(examples(task.type), 1):
            answer = ({"reasoning": ex.reasoning} if method.cot else {}) | {"num": ex.num, "den": ex.den}
            shown.append(templates.render("baselines/example.txt", number=str(i), plant=ex.plant,
                                          requirements=ex.requirements, answer=json.dumps(answer)))
        values["examples"] = "\n\n".join(shown)
    return [{"role": "system", "content": templates.load("baselines/system.txt")},
            {"role": "user", "content": templates.render(f"baselines/{name}.txt", **values)}]


def _single(attempt: Attempt, agent: int, answer: Answer, seconds: float, names: tuple[str, ...]) -> DesignResult:
    """A one-iteration :class:`DesignResult` (the shape the loop returns)."""
    if attempt.success:
        reason = "requirements met by the single design"
    elif attempt.assessment is not None:
        reason = "the single design fails: " + attempt.assessment.feedback()
    else:
        reason = f"no usable design: {attempt.error}"
    if attempt.performance is not None and not attempt.performance.stable:
        reason = "no stable design found: the single design is unstable"
    best = attempt if attempt.performance is not None and attempt.performance.stable else None
    return DesignResult(attempt.success, agent, 1, [attempt], best, reason, answer.prompt_tokens,
                        answer.completion_tokens, seconds, names)


class _PidTuner:
    """Stands in for a proposer in traces."""

    backend, model, adapter = "none", "pidtune", None

    def __init__(self, model: str = "pidtune"):
        self.model = model

    def close(self) -> None:
        """Nothing to release."""


PID_NAMES = ("Kp", "Ki", "Kd", "Tf", "wc", "C", "Ts")
SIMC_NAMES = ("omega_L", "beta_b", "beta_l", "tau_c", "Kc", "tau_I", "tau_D")


class Solver:
    """Solves tasks with one method; holds the chat backend (if any) for its whole life."""

    def __init__(self, config: RunConfig):
        self.config = config
        self.method = config.check()
        self.proposer: Any = _PidTuner(self.method.name)
        if self.method.kind not in ("pidtune", "simc"):
            kind = proposer_kind(self.method.proposer or config.backend)
            threads = config.n_threads if "n_threads" in kind.options else None  # the runner's per-worker share
            self.proposer = protocol_proposer(kind.name, config.run_protocol, seed=config.seed, model=config.model,
                                              adapter=config.adapter, base_url=config.base_url,
                                              api_key_env=config.api_key_env, n_threads=threads,
                                              perturb=config.perturb)

    def options(self, trial: int) -> LoopOptions:
        """The method's loop switches with this run's budget and sampling settings."""
        c = self.config
        return dataclasses.replace(self.method.switches, max_iter=c.max_iter, compact=c.compact,
                                   protocol=c.run_protocol if c.run_protocol in BY_NAME else PAPER.name,
                                   temperature=c.temperature, max_tokens=c.max_tokens,
                                   seed=trial_seed(c.seed, trial))

    def solve(self, task: Task, trial: int, trace: Path | None = None) -> Row:
        """Run the method on one task; the trace lands at ``trace`` only once complete."""
        key = f"{task.type}/{task.id}/{trial}"
        partial = trace.with_name(f"{trace.name}.{os.getpid()}.part") if trace else None
        tw = TraceWriter(partial) if partial else None
        completed = False
        try:
            if tw is not None:
                tw.write(TASK_RECORD, task=key, type=task.type, id=task.id, trial=trial, method=self.method.name,
                         protocol=self.config.run_protocol,
                         plant=task.plant.to_dict(), requirements=task.requirements.to_dict(),
                         gain_margin_min=task.gain_margin_min, overshoot_max=task.overshoot_max)
            if self.method.kind == "loop":
                result = run_design(task.plant, task.requirements, self.proposer, options=self.options(trial),
                                    trace=tw, task=key)
            elif self.method.kind == "oneshot":
                result = self._one_call(task, trial, tw, key)
            elif self.method.kind == "simc":
                result = self._simc(task, trial, tw, key)
            else:
                result = self._pidtune(task, trial, tw, key)
            completed = True
        finally:
            if tw is not None:
                tw.close()
                if completed:
                    os.replace(partial, trace)
                else:
                    partial.unlink(missing_ok=True)
        return _row(task, trial, self.method.name, result, self.config.run_protocol)

    def _one_call(self, task: Task, trial: int, tw: TraceWriter | None, key: str) -> DesignResult:
        start = time.perf_counter()
        spec = AGENTS[task.agent]
        messages = baseline_messages(self.method, task)
        context = DesignContext(spec, task.plant, task.requirements, ())
        answer = self.proposer.propose(messages, coefficient_schema(self.method.cot), context, self.options(trial))
        attempt = realise(answer, spec, task.plant, task.requirements, python_agent=False)
        if self.method.cot and isinstance(answer.parsed, dict) and isinstance(answer.parsed.get("reasoning"), str):
            attempt = dataclasses.replace(attempt, design=answer.parsed["reasoning"])
        result = _single(attempt, spec.number, answer, time.perf_counter() - start, ())
        if tw is not None:
            trace_iteration(tw, key, spec.number, self.proposer, 1, messages, answer, attempt)
            tw.write("final", task=key, **result.to_dict())
        return result

    def _pidtune(self, task: Task, trial: int, tw: TraceWriter | None, key: str) -> DesignResult:
        start = time.perf_counter()
        req = task.requirements
        if task.plant.order >= 3:
            wc = c = ts = None
        else:
            wc, c, ts = pidtune.crossover_draw(self.config.seed, trial, task.type, task.id,
                                               (req.settling_time_min, req.settling_time_max))
        tuned = pidtune.tune(task.plant, req.phase_margin_min, wc)
        names = PID_NAMES if c is not None else PID_NAMES[:5]
        if tuned.gains is None:
            attempt = Attempt([], design=tuned.note, error=tuned.note)
        else:
            g = tuned.gains
            params = [g.kp, g.ki, g.kd, g.tf, tuned.wc] + ([c, ts] if c is not None else [])
            try:
                k = g.controller()
                perf = measure(task.plant, k)
                attempt = Attempt(params, perf, assess(perf, req), k, tuned.note)
            except (ControlAgentError, ValueError, ArithmeticError) as exc:
                attempt = Attempt(params, design=tuned.note, error=str(exc))
        answer = Answer(tuned.note, None, None, 0, 0, time.perf_counter() - start)
        result = _single(attempt, task.agent, answer, time.perf_counter() - start, names)
        if tw is not None:
            trace_iteration(tw, key, task.agent, self.proposer, 1, [], answer, attempt)
            tw.write("final", task=key, **result.to_dict())
        return result

    def _simc(self, task: Task, trial: int, tw: TraceWriter | None, key: str) -> DesignResult:
        """The SIMC design for the task's margin, measured and judged like any design."""
        start = time.perf_counter()
        req = task.requirements
        names = SIMC_NAMES[:3] if AGENTS[task.agent].lead else SIMC_NAMES[:2]
        try:
            d = simc.design(task.plant, req.phase_margin_min)
        except ControlAgentError as exc:
            attempt = Attempt([], design=str(exc), error=str(exc))
            note = str(exc)
        else:
            t = d.tuning
            attempt = Attempt(list(d.knobs) + [t.tau_c, t.kc, t.tau_i, t.tau_d], d.performance,
                              assess(d.performance, req), d.controller, d.note)
            note = d.note
            names = names + SIMC_NAMES[3:]
        answer = Answer(note, None, None, 0, 0, time.perf_counter() - start)
        result = _single(attempt, task.agent, answer, time.perf_counter() - start, names)
        if tw is not None:
            trace_iteration(tw, key, task.agent, self.proposer, 1, [], answer, attempt)
            tw.write("final", task=key, **result.to_dict())
        return result

    def close(self) -> None:
        self.proposer.close()


def _row(task: Task, trial: int, method: str, result: DesignResult, protocol: str) -> Row:
    """The results line of one design, with the gain-margin verdict of its final design."""
    d = result.to_dict()
    best = result.best
    success_gm = bool(best is not None and best.performance is not None
                      and assess(best.performance, task.requirements_with_gain_margin()).success)
    return Row(task.type, task.id, trial, method, result.agent, bool(d["success"]), success_gm, result.iterations,
               d["parameters"], d["controller"], d["metrics"], d["verdicts"], d["reason"], d["tokens"],
               round(result.seconds, 6), protocol, result.resamples)
