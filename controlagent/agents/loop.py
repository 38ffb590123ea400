"""The one design loop every task-specific agent runs (paper Algorithm 1; ``docs/design-loop.md``).

Each iteration builds the prompt (instruction, requirements, the memory of earlier
designs, feedback on the last one, the response format), asks the proposer for JSON
constrained to the agent's knobs, lets Python build and measure the controller, and
stops on success or when the budget is spent. A broken answer becomes feedback and
counts as an iteration; nothing in an answer can crash the loop.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence

from controlagent.control._blas import single_thread_blas
from controlagent.agents import stall, templates
from controlagent.agents.rules import STEP_CONSTANTS, STEP_WORDS
from controlagent.agents.specs import AGENTS, AgentSpec
from controlagent.agents.table import Candidate, design_table, render_table
from controlagent import protocols
from controlagent.control.evaluator import measure
from controlagent.checks.arithmetic import slips
from controlagent.checks.brackets import false_brackets
from controlagent.errors import ControlAgentError
from controlagent.control.loopshape import Controller, loop_shaping
from controlagent.agents.memory import Attempt, DesignMemory, best_attempt, crossover_moves, number, round_to
from controlagent.control.plant import Plant
from controlagent.protocols import check_protocol
from controlagent.control.requirements import Requirements, assess
from controlagent.checks.claims import step_defects
from controlagent.outputs.trace_file import TraceWriter
from controlagent.arguments import finite_number


@dataclass(frozen=True)
class LoopOptions:
    """Budget, sampling, the paper's ablation switches and the protocol (:mod:`controlagent.protocols`)."""

    max_iter: int | None = None
    iterate: bool = True
    instruction: bool = True
    python_agent: bool = True
    feedback: bool = True
    compact: bool = False
    protocol: str = protocols.DEFAULT.name
    temperature: float | None = None
    seed: int | None = None
    max_tokens: int | None = None
    patience: int = stall.PATIENCE  # stop after this many iterations without progress (0: use the whole budget)
    refused: int = stall.REFUSED  # ... or this many in a row resampled to the limit (0: never)

    def __post_init__(self) -> None:
        check_protocol(self.protocol)
        if self.patience < 0 or self.refused < 0:
            raise ControlAgentError(f"patience and refused must be at least 0, got {self.patience}, {self.refused}")

    @property
    def table(self) -> bool:
        """Whether the prompt carries Python's design table (the assisted protocol)."""
        return protocols.get(self.protocol).shows_table and self.python_agent


@dataclass(frozen=True)
class DesignContext:
    """What a rule-based proposer may read directly; language models read the messages."""

    spec: AgentSpec
    plant: Plant
    requirements: Requirements
    attempts: tuple[Attempt, ...]
    table: tuple[list[Candidate], int] | None = None  # this iteration's design table and the expert's row


@dataclass(frozen=True)
class Answer:
    """A proposer's reply to one prompt."""

    text: str
    parsed: Any
    error: str | None = None
    prompt_tokens: int = 0
    completion_tokens: int = 0
    seconds: float = 0.0
    teach: bool = True  # False: not an answer to learn from (a teacher's deliberate bad start)


class Proposer(Protocol):
    """Anything that answers a design prompt: an LLM backend wrapper or the expert."""

    backend: str
    model: str
    adapter: str | None

    def propose(self, messages: list[dict[str, str]], schema: dict[str, Any], context: DesignContext,
                options: LoopOptions) -> Answer:
        ...


@dataclass
class DesignResult:
    """Outcome of one design loop: the successful design, or the best failure and why."""

    success: bool
    agent: int
    iterations: int
    attempts: list[Attempt]
    best: Attempt | None
    reason: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    seconds: float = 0.0
    knob_names: Sequence[str] = field(default_factory=tuple)
    resamples: int = 0  # model calls asked again (a repeated design or a wrong step), never measured

    def to_dict(self) -> dict[str, Any]:
        b = self.best
        return {
            "success": self.success, "agent": self.agent, "iterations": self.iterations,
            "resamples": self.resamples,
            "parameters": dict(zip(self.knob_names, b.parameter)) if b and b.parameter else None,
            "controller": b.controller.to_dict() if b and b.controller else None,
            "metrics": b.performance.to_dict() if b and b.performance else None,
            "verdicts": b.assessment.to_dict() if b and b.assessment else None,
            "reason": self.reason,
            "tokens": {"prompt": self.prompt_tokens, "completion": self.completion_tokens},
            "seconds": self.seconds,
        }


def current_table(spec: AgentSpec, plant: Plant, req: Requirements, memory: DesignMemory,
                  options: LoopOptions) -> tuple[list[Candidate], int] | None:
    """This iteration's design table (rows, the expert's row), or None when the prompt carries none."""
    if not options.table:
        return None
    return design_table(spec.number, plant, req, memory.attempts, loop_budget(spec, options))


def loop_budget(spec: AgentSpec, options: LoopOptions) -> int:
    """Iterations the loop runs at most: one without iteration, else ``max_iter`` or the agent's budget."""
    return 1 if not options.iterate else (options.max_iter or spec.budget)


def poles_line(plant: Plant) -> str:
    """The plant's poles, two significant digits, conjugate pairs once: ``-1±4.9j, -2``."""
    out = []
    for p in sorted(plant.poles, key=lambda z: (z.real, -abs(z.imag))):
        tol = 1e-12 * max(abs(p), 1.0)  # round-off of np.roots: a part this small is zero
        if p.imag < -tol:
            continue
        re = number(round_to(float(p.real), 2)) if abs(p.real) > tol else "0"
        out.append(f"{re}±{number(round_to(float(p.imag), 2))}j" if p.imag > tol else re)
    return ", ".join(out) or "none"


def build_messages(spec: AgentSpec, plant: Plant, req: Requirements, memory: DesignMemory,
                   options: LoopOptions, table: tuple[list[Candidate], int] | None = None) -> list[dict[str, str]]:
    """The exact chat an agent sends at this iteration (``table``: :func:`current_table`, when already built).

    The compact paper-protocol chat (the paper specialist's, docs/protocols.md) adds the
    plant's poles and gives every memory line its verdicts, from ``prompts/paper/``.
    """
    own = protocols.get(options.protocol).prompt_folder if options.compact and options.python_agent else None
    paper = own is not None  # the protocol's own compact chat: the poles line, memory lines with verdicts
    if options.instruction:
        system = templates.load(("compact/" if options.compact else "") + spec.instruction)
    else:
        system = "You are a control engineer tuning a feedback controller."
    c = "compact/" if options.compact else ""
    lines = memory.render(options.compact, paper=(req, plant.is_stable) if paper else None)
    mem = templates.load(c + "memory_header.txt") + "\n" + "\n".join(lines) if lines else templates.load(c + "memory_empty.txt")
    fb = ""
    last = memory.attempts[-1] if memory.attempts else None
    if options.feedback and last is not None and not last.success:
        if last.performance is None:
            sentences = last.error or ""
        else:
            sentences = last.assessment.brief() if options.compact else last.assessment.feedback()
        fb = templates.load(c + "feedback_header.txt") + (" " if options.compact else "\n") + sentences + "\n"
    folder = own or c
    if options.python_agent:
        fmt = templates.render(folder + "response_format.txt",
                               names=", ".join(f"<{n}>" for n in spec.knob_names))
    else:
        fmt = templates.load("response_format_coefficients.txt")
    if table is None:
        table = current_table(spec, plant, req, memory, options)
    rows = render_table(table[0], spec.knob_names, options.compact) + "\n" if table is not None else ""
    facts = {"poles": poles_line(plant)} if paper else {}
    user = templates.render(folder + "design_user.txt", plant=str(plant), **facts,
                            requirements=req.brief() if options.compact else req.describe(), memory=mem,
                            feedback=fb, table=rows, format=fmt)
    return [{"role": "system", "content": system}, {"role": "user", "content": user}]


COEFFICIENT_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "design": {"type": "string", "maxLength": 400},
        "num": {"type": "array", "items": {"type": "number", "minimum": -1e6, "maximum": 1e6}, "minItems": 1, "maxItems": 4},
        "den": {"type": "array", "items": {"type": "number", "minimum": -1e6, "maximum": 1e6}, "minItems": 1, "maxItems": 4},
    },
    "required": ["design", "num", "den"],
}


def knob_values(parsed: Any, spec: AgentSpec) -> list[float] | None:
    """An answer's ``parameter`` as floats, or None unless it holds one finite number per knob."""
    values = parsed.get("parameter") if isinstance(parsed, dict) else None
    if not isinstance(values, list) or len(values) != len(spec.knobs) or not all(
            finite_number(v) for v in values):
        return None
    return [float(v) for v in values]


def out_of_bounds(values: Sequence[float], spec: AgentSpec) -> list[str]:
    """A sentence for each knob outside its bound (``beta_b = 480 is above its bound <= 100``)."""
    return [p for p in (k.check(v) for k, v in zip(spec.knobs, values)) if p]


def realise(answer: Answer, spec: AgentSpec, plant: Plant, req: Requirements, python_agent: bool = True) -> Attempt:
    """Turn an answer into a measured attempt; every defect becomes ``Attempt.error``."""
    parsed = answer.parsed
    design = parsed.get("design", "") if isinstance(parsed, dict) else ""
    design = design if isinstance(design, str) else ""
    if answer.error or not isinstance(parsed, dict):
        return Attempt([], design=design, error=f"the answer was not usable JSON ({answer.error or 'no object'})")
    try:
        if python_agent:
            values = knob_values(parsed, spec)
            if values is None:
                return Attempt([], design=design,
                               error=f"'parameter' must hold {len(spec.knobs)} numbers: {', '.join(spec.knob_names)}")
            problems = out_of_bounds(values, spec)
            if problems:
                return Attempt(values, design=design, error="; ".join(problems))
            controller = loop_shaping(plant, *values)
        else:
            values = []
            controller = Controller.from_coeffs(parsed.get("num") or [], parsed.get("den") or [])
        perf = measure(plant, controller)
    except (ControlAgentError, ValueError, TypeError, ArithmeticError) as exc:
        return Attempt(values if python_agent else [], design=design, error=str(exc))
    return Attempt(values, perf, assess(perf, req), controller, design)


#: Extra model calls per iteration while the answer repeats a measured design or is refused (:func:`rejection`).
MAX_RESAMPLES = 2
#: The sampling temperature of such a call (at least): a repeat at T = 0.2 tends to repeat again.
RESAMPLE_TEMPERATURE = 0.8
#: Knobs within this relative distance of a measured design's count as the same design.
REPEAT_TOLERANCE = 5e-3


def repeats(parsed: Any, attempts: Sequence[Attempt]) -> int | None:
    """The 1-based memory line whose knobs an answer repeats, or None.

    >>> from controlagent.control.plant import parse_plant
    >>> g = parse_plant("5/(s+2)")
    >>> a = Attempt([4.5, 3.0], measure(g, loop_shaping(g, 4.5, 3.0)))
    >>> repeats({"parameter": [4.5, 3]}, [Attempt([2.0, 3.0]), a]), repeats({"parameter": [4.8, 3]}, [a])
    (2, None)
    """
    values = parsed.get("parameter") if isinstance(parsed, dict) else None
    if not isinstance(values, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                               for v in values):
        return None
    for i, a in enumerate(attempts):
        if a.performance is None or len(a.parameter) != len(values):
            continue
        if all(math.isclose(v, w, rel_tol=REPEAT_TOLERANCE, abs_tol=1e-12) for v, w in zip(values, a.parameter)):
            return i + 1
    return None


def rejection(parsed: Any, context: DesignContext, steps: bool, prompt: str = "") -> dict[str, Any] | None:
    """Why an answer is asked again rather than measured, or None to measure it.

    ``{"repeats": line}`` when it repeats a measured design. With ``steps`` (the paper
    protocol, where the model works the knobs out) also, each key only when non-empty:

    * ``slips``: steps written in its ``design`` with a wrong result (:func:`controlagent.checks.arithmetic.slips`);
    * ``brackets``: a ``between a and b`` the measured designs contradict (:func:`controlagent.checks.brackets.false_brackets`);
    * ``bounds``: knobs outside their bounds, which Python could not measure;
    * for a ``design`` written in the teacher's steps only (:func:`controlagent.checks.claims.in_steps`),
      ``mismatches``: knobs other than the steps give, an unnamed one other than the last
      measured design's (:func:`controlagent.checks.claims.mismatches`), and ``ungrounded``: operands
      that are not numbers of ``prompt`` (the user message), results written before them or
      constants of the steps (:func:`controlagent.checks.claims.ungrounded`; only with a ``prompt``),
      and ``wrong_way``: a crossover moved against the last measured design's verdict
      (:func:`controlagent.checks.claims.wrong_way`).

    >>> from controlagent.control.plant import parse_plant
    >>> g = parse_plant("5/(s+2)")
    >>> context = DesignContext(AGENTS[1], g, Requirements(60, 0.5, 3.0), ())
    >>> rejection({"design": "slow: 2*0.4 = 0.9", "parameter": [0.9, 300]}, context, True)
    {'slips': ['2*0.4 = 0.9'], 'bounds': ['beta_b = 300 is above its bound <= 100']}
    >>> rejection({"design": "slow: 2*0.4 = 0.9", "parameter": [0.9, 300]}, context, False) is None
    True
    """
    line = repeats(parsed, context.attempts)
    if line is not None:
        return {"repeats": line}
    if not steps or not isinstance(parsed, dict):
        return None
    design = parsed.get("design")
    moves = crossover_moves(context.attempts, context.requirements, context.plant.is_stable)
    values = knob_values(parsed, context.spec)
    why = {"slips": slips(design), "brackets": false_brackets(design, moves),
           "bounds": out_of_bounds(values, context.spec) if values is not None else []}
    if values is not None:
        last = next((a.parameter for a in reversed(context.attempts) if a.performance is not None), None)
        why |= step_defects(design, values, last, prompt, context.spec.knob_names, STEP_WORDS, STEP_CONSTANTS,
                            moves)
    why = {k: v for k, v in why.items() if v}
    return why or None


def resample_options(options: LoopOptions, n: int) -> LoopOptions:
    """Sampling settings of the ``n``-th resample: another seed and a warmer temperature."""
    seed = None if options.seed is None else (options.seed + 7919 * n) % (2**32 - 1)
    return dataclasses.replace(options, seed=seed, temperature=max(options.temperature or 0.0, RESAMPLE_TEMPERATURE))


def trace_iteration(trace: TraceWriter, task: str | None, agent: int, proposer: Proposer, k: int,
                    messages: list[dict[str, str]], answer: Answer, attempt: Attempt) -> None:
    """Write one ``iteration`` record (schema in :mod:`controlagent.outputs.trace_file`)."""
    trace.write("iteration", task=task, agent=agent, backend=proposer.backend, model=proposer.model,
                adapter=proposer.adapter, iteration=k, messages=messages, raw_answer=answer.text,
                parsed=answer.parsed if isinstance(answer.parsed, (dict, list)) else None,
                parameter=attempt.parameter,
                controller=attempt.controller.to_dict() if attempt.controller else None,
                metrics=attempt.performance.to_dict() if attempt.performance else None,
                verdicts=attempt.assessment.to_dict() if attempt.assessment else None,
                success=attempt.success,
                feedback=(attempt.assessment.feedback() if attempt.assessment else attempt.error) or "",
                error=attempt.error, tokens={"prompt": answer.prompt_tokens, "completion": answer.completion_tokens},
                seconds=answer.seconds, teach=answer.teach)


def run_design(
    plant: Plant,
    req: Requirements,
    proposer: Proposer,
    spec: AgentSpec | None = None,
    options: LoopOptions = LoopOptions(),
    trace: TraceWriter | None = None,
    task: str | None = None,
    on_iteration: Callable[[int, Attempt], None] | None = None,
) -> DesignResult:
    """Iterate until the requirements hold or the budget is spent (BLAS pinned to one thread meanwhile)."""
    with single_thread_blas():
        return _run_design(plant, req, proposer, spec or AGENTS[plant.agent], options, trace, task, on_iteration)


def _run_design(plant: Plant, req: Requirements, proposer: Proposer, spec: AgentSpec, options: LoopOptions,
                trace: TraceWriter | None, task: str | None,
                on_iteration: Callable[[int, Attempt], None] | None) -> DesignResult:
    budget = loop_budget(spec, options)
    memory = DesignMemory(spec.knob_names)
    schema = spec.schema() if options.python_agent else COEFFICIENT_SCHEMA
    start = time.perf_counter()
    ptok = ctok = resamples = 0
    steps = protocols.get(options.protocol).checks_steps
    # A rule (the expert, stepwise) keeps its whole budget: its long searches are deliberate
    # (the expert's second split on curated higher-order tasks lands at iterations 9 and 27),
    # and its designs cost nothing next to a model's.
    progress = stall.Stall(options.patience if getattr(proposer, "samples", True) else 0, options.refused)
    stopped = None
    for k in range(1, budget + 1):
        table = current_table(spec, plant, req, memory, options)
        messages = build_messages(spec, plant, req, memory, options, table)
        context = DesignContext(spec, plant, req, tuple(memory.attempts), table)
        answer = proposer.propose(messages, schema, context, options)
        ptok += answer.prompt_tokens
        ctok += answer.completion_tokens
        asked = 0
        for n in range(1, MAX_RESAMPLES + 1 if getattr(proposer, "samples", False) else 1):
            why = rejection(answer.parsed, context, steps, messages[-1]["content"]) if options.python_agent else None
            if why is None:
                break
            asked = n
            if trace is not None:
                trace.write("resample", task=task, iteration=k, repeats=why.get("repeats"),
                            slips=why.get("slips", []), brackets=why.get("brackets", []),
                            bounds=why.get("bounds", []), mismatches=why.get("mismatches", []),
                            ungrounded=why.get("ungrounded", []), wrong_way=why.get("wrong_way", []),
                            raw_answer=answer.text,
                            tokens={"prompt": answer.prompt_tokens, "completion": answer.completion_tokens})
            resamples += 1
            answer = proposer.propose(messages, schema, context, resample_options(options, n))
            ptok += answer.prompt_tokens
            ctok += answer.completion_tokens
        attempt = realise(answer, spec, plant, req, options.python_agent)
        memory.add(attempt)
        if trace is not None:
            trace_iteration(trace, task, spec.number, proposer, k, messages, answer, attempt)
        if on_iteration is not None:
            on_iteration(k, attempt)
        if attempt.success:
            break
        progress.add(attempt, req, asked == MAX_RESAMPLES)
        stopped = progress.reason() if k < budget else None
        if stopped is not None:
            break
    best = best_attempt(memory.attempts, req)
    success = bool(best and best.success)
    if success:
        reason = f"requirements met at iteration {len(memory.attempts)}"
    elif best is None:
        measured = any(a.performance is not None for a in memory.attempts)
        reason = (f"no stable design found in {len(memory.attempts)} iteration(s)" if measured
                  else f"no usable design in {len(memory.attempts)} iteration(s)")
    else:
        spent = (f"stopped early at iteration {len(memory.attempts)} of {budget}: {stopped}" if stopped
                 else f"budget of {budget} iteration(s) spent")
        reason = spent + "; best stable design: " + (best.assessment.feedback() if best.assessment else "")
    if stopped and best is None:
        reason += f"; stopped early at iteration {len(memory.attempts)} of {budget}: {stopped}"
    result = DesignResult(success, spec.number, len(memory.attempts), memory.attempts, best, reason, ptok, ctok,
                          time.perf_counter() - start, spec.knob_names, resamples)
    if trace is not None:
        trace.write("final", task=task, **result.to_dict())
    return result
