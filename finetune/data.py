"""Teacher traces and the chat-format SFT dataset built from them.

A training example is the exact chat one design iteration sent (``messages`` of an
``iteration`` trace record) followed by the answer that was given (``raw_answer``) as
the assistant turn. Only trajectories that ended in success are kept unless asked
otherwise; identical (messages, answer) pairs are kept once; the train/validation split
is by task, so no task contributes iterations to both sides.
"""

from __future__ import annotations

import hashlib
import json
import random
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence, TextIO

from controlagent.agents.loop import knob_values
from controlagent.agents.rules import STEP_CONSTANTS, STEP_WORDS
from controlagent.agents.specs import AGENTS
from controlagent.checks.arithmetic import slips
from controlagent.checks.brackets import false_brackets
from controlagent.errors import ControlAgentError
from controlagent.finetune import dataset_out
from controlagent.finetune.errors import FinetuneError
from controlagent.finetune.moves import design_text, move_kind
from controlagent.finetune.sources import per_source, teacher_protocols, teacher_seeds
from controlagent.protocols import DEFAULT, get as get_protocol
from controlagent.checks.claims import step_defects
from controlagent.finetune.traces import TraceDefect, read_records, unconfirmed

if TYPE_CHECKING:
    from controlagent.control.plant import Plant
    from controlagent.control.requirements import Requirements
    from controleval.tasks import Task

#: The seed of the evaluation task set (``controleval.runner.BUILTIN_SEED``); never trained on.
EVAL_SEED = 0


def perturbed_tasks(tasks: Sequence[Task], share: float, seed: int) -> list[Task]:
    """The ``round(share * len(tasks))`` tasks of one type that the perturbed pass reruns.

    A seeded choice by task (type, id), so a rerun of the teacher picks the same ones.
    """
    if not 0.0 <= share <= 1.0:
        raise FinetuneError(f"--perturb must be in [0, 1], got {share}")

    def rank(task: Task) -> str:
        return hashlib.sha256(json.dumps([seed, task.type, task.id]).encode()).hexdigest()

    chosen = {id(t) for t in sorted(tasks, key=rank)[: round(share * len(tasks))]}
    return [t for t in tasks if id(t) in chosen]


def training_task_set(seed: int, n: int | None = None, types: Sequence[str] | None = None,
                      limit: int | None = None, engineering: int = 0, tuning: int = 0) -> dict[str, list[Task]]:
    """The generated training tasks of one seed: ControlEval's nine types, random higher-order
    plants (never the curated 50) and, with ``engineering`` > 0, that many random plants of
    each engineering family (:func:`controleval.engineering.training_tasks`); ``tuning`` > 0
    adds that many of each tuning family (:func:`controleval.tuning.training_tasks`)."""
    from controleval.engineering import training_tasks as engineering_tasks
    from controleval.generate import TASKS_PER_TYPE, generate
    from controleval.higher_order import training_tasks

    tasks = generate(seed, n or TASKS_PER_TYPE)
    if types is None or "higher_order" in types:
        tasks["higher_order"] = training_tasks(seed, min(n or TASKS_PER_TYPE, limit or TASKS_PER_TYPE))
    if engineering:
        from controleval.engineering import DRAWS

        wanted = tuple(f for f in DRAWS if types is None or f in types)
        if wanted:
            tasks.update(engineering_tasks(seed, min(engineering, limit or engineering), wanted))
    if tuning:
        from controleval.tuning import FAMILIES, training_tasks as tuning_tasks

        chosen = tuple(f for f in FAMILIES if types is None or f in types)
        if chosen:
            tasks.update(tuning_tasks(seed, min(tuning, limit or tuning), chosen))
    return tasks


def check_training_seeds(seeds: Sequence[int]) -> None:
    """Refuse no seeds, a negative one, or the evaluation set's, before any work starts."""
    from controleval.runner import BUILTIN_SEED

    if not seeds:
        raise FinetuneError("give at least one seed")
    bad = [s for s in seeds if s in (EVAL_SEED, BUILTIN_SEED) or s < 0]
    if bad:
        raise FinetuneError(f"seed {bad[0]} is the evaluation set (or negative); train on other seeds, e.g. 1000+")


def run_agent(seeds: Sequence[int], out: str | Path, config: Any, *, types: Sequence[str] | None = None,
              limit: int | None = None, trials: int = 1, workers: int = 1, engineering: int = 0,
              progress: TextIO | None | bool = True, batch: int | None = None,
              tuning: int = 0) -> list[Path]:
    """Run any agent (a :class:`controleval.methods.RunConfig`) on the training tasks of each seed.

    The traces of an LLM agent (the local specialist sampling at T > 0, a larger GGUF, an
    OpenAI-compatible endpoint) become training data the same way a rule teacher's do:
    ``finetune data`` keeps the trajectories Python verified. One run directory per seed,
    ``out/seed-<seed>``, resumable like any eval run. ``batch``: design loops decoded
    together (:func:`controleval.batched.batch_size`).
    """
    from controleval.runner import TaskSet, run

    check_training_seeds(seeds)
    stream = sys.stderr if progress is True else (progress or None)
    dirs = []
    for seed in dict.fromkeys(seeds):
        tasks = training_task_set(seed, types=types, limit=limit, engineering=engineering, tuning=tuning)
        run_dir = Path(out) / f"seed-{seed}"
        command = ["controlagent", "finetune", "collect", "--seeds", str(seed), "--protocol", config.run_protocol]
        run(TaskSet(tasks, f"generated-seed-{seed}"), config, run_dir, types=types, limit=limit, trials=trials,
            workers=workers, command=command, progress=stream, batch=batch)
        dirs.append(run_dir)
    return dirs


def run_teacher(seeds: Sequence[int], out: str | Path, *, compact: bool = True, types: Sequence[str] | None = None,
                limit: int | None = None, n: int | None = None, workers: int = 1, perturb: float = 0.4,
                progress: TextIO | None | bool = True, protocol: str = DEFAULT.name,
                teacher: str | None = None, engineering: int = 0, tuning: int = 0) -> list[Path]:
    """Run a rule teacher on ``generate(seed)`` tasks, one run directory per seed under `out`.

    The teacher is ``teacher`` (a rule method: ``expert``, ``stepwise``), by default the
    expert in the assisted protocol and ``stepwise`` in the paper protocol, whose answers
    show arithmetic a small model can learn.

    The higher-order type has no generator in the paper; its training tasks come from
    :func:`controleval.higher_order.training_tasks` (random plants, never the curated 50).

    Each ``out/seed-<seed>`` is an ordinary eval run directory (``results.jsonl``,
    ``traces/*.jsonl``, manifest), so it can be resumed and reported like any run.
    With ``perturb`` > 0 a second pass, ``out/seed-<seed>-perturbed``, reruns that share
    of the tasks of each type (:func:`perturbed_tasks`, after ``types`` and ``limit``),
    and only those, each from a deliberately wrong first bandwidth (traced with
    ``teach: false`` and never a training target; the expert is run with ``perturb=1``
    on them), so the data also holds prompts with memory and feedback and the expert's
    recovery from them. ``engineering`` adds that many random plants of each engineering
    family per seed, ``tuning`` that many of each tuning family (:func:`training_task_set`).
    """
    from controleval.methods import RunConfig
    from controleval.runner import TaskSet, run, select_tasks

    check_training_seeds(seeds)
    if not 0.0 <= perturb <= 1.0:
        raise FinetuneError(f"--perturb must be in [0, 1], got {perturb}")
    stream = sys.stderr if progress is True else (progress or None)
    dirs = []
    for seed in dict.fromkeys(seeds):
        tasks = training_task_set(seed, n, types, limit, engineering, tuning)
        command = ["controlagent", "finetune", "teacher", "--seeds", str(seed), "--perturb", str(perturb)]
        if engineering:
            command += ["--engineering", str(engineering)]
        if tuning:
            command += ["--tuning", str(tuning)]
        clean = TaskSet(tasks, f"generated-seed-{seed}")
        passes = [("", clean, types, limit, 0.0)]
        if perturb:
            subset = {t: perturbed_tasks(v, perturb, seed) for t, v in select_tasks(tasks, types, limit).items()}
            subset = {t: v for t, v in subset.items() if v}
            if subset:  # only the chosen tasks, each perturbed (the expert at perturb=1)
                passes.append(("-perturbed", TaskSet(subset, clean.source), None, None, 1.0))
        for suffix, task_set, pass_types, pass_limit, share in passes:
            run_dir = Path(out) / f"seed-{seed}{suffix}"
            config = RunConfig(method=teacher or get_protocol(protocol).teacher, compact=compact,
                               seed=seed, perturb=share, protocol=protocol)
            run(task_set, config, run_dir, types=pass_types, limit=pass_limit, workers=workers,
                command=[*command, "--protocol", protocol], progress=stream)
            dirs.append(run_dir)
    return dirs


@dataclass(frozen=True)
class Example:
    """One supervised example: a prompt chat and the assistant answer to learn."""

    messages: list[dict[str, str]]
    answer: str
    task: str
    agent: int
    iteration: int
    source: str

    def to_row(self) -> dict[str, Any]:
        return {"messages": [*self.messages, {"role": "assistant", "content": self.answer}], "task": self.task,
                "agent": self.agent, "iteration": self.iteration, "source": self.source}


def trace_files(run_dirs: Iterable[str | Path]) -> list[Path]:
    """Every trace file under the given run directories (or trace files / trace folders)."""
    files: list[Path] = []
    for d in run_dirs:
        p = Path(d)
        if p.is_file():
            files.append(p)
        elif p.is_dir():
            found = sorted(p.rglob("*.jsonl"))
            found = [f for f in found if f.name != "results.jsonl"]
            if not found:
                raise FinetuneError(f"{p} holds no trace files")
            files.extend(found)
        else:
            raise FinetuneError(f"no such run directory or trace file: {p}")
    return files


def _task_record(records: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The record saying what was asked: a benchmark ``task`` record, else a design's ``route``."""
    return next((r for r in records if r.get("kind") == "task"), None) or \
        next((r for r in records if r.get("kind") == "route" and r.get("plant")), None)


def _task_key(record: dict[str, Any] | None, path: Path) -> str:
    """A task's identity from its content (plant and requirements), so seeds never collide."""
    if record is None or not isinstance(record.get("plant"), dict) or not isinstance(record.get("requirements"), dict):
        return f"file:{path.resolve()}"
    from controleval.tasks import content_key

    return content_key(record["plant"], record["requirements"])[:16]


_BAD_RECORD = (ControlAgentError, ArithmeticError, ValueError, TypeError, KeyError)


def _task_problem(task: dict[str, Any] | None) -> tuple[Plant, Requirements] | None:
    """The plant and requirements a trace's task record states, or None when it states no usable pair."""
    from controlagent.control.plant import Plant
    from controlagent.control.requirements import Requirements

    try:
        plant = task["plant"]  # type: ignore[index]
        return (Plant.from_coeffs(plant["num"], plant["den"], plant.get("delay") or 0.0),
                Requirements.from_dict(task["requirements"]))  # type: ignore[index]
    except _BAD_RECORD:
        return None


def verified(records: Sequence[dict[str, Any]]) -> bool:
    """Whether the trajectory's final controller meets the task's requirements when Python
    measures it again from the trace's numbers alone (a trace's own ``success`` is not trusted)."""
    from controlagent.control.evaluator import measure
    from controlagent.control.loopshape import Controller
    from controlagent.control.requirements import assess

    problem = _task_problem(_task_record(records))
    final = next((r for r in reversed(records) if r.get("kind") == "final"), None)
    if problem is None or final is None or not isinstance(final.get("controller"), dict):
        return False
    try:
        ctrl = final["controller"]
        k = Controller.from_coeffs(ctrl["num"], ctrl["den"])
        return assess(measure(problem[0], k), problem[1]).success
    except _BAD_RECORD:
        return False


@dataclass(frozen=True)
class Trajectory:
    """The trainable examples of one successful design loop, with its length and start."""

    examples: list[Example]
    task: str
    iterations: int
    perturbed: bool  # its first answer was a teacher's deliberate bad start
    verified: bool  # it succeeded, and Python confirmed that from the trace's numbers


def _move_reader(task: dict[str, Any] | None) -> Callable[[dict[str, Any]], tuple[float, int] | None]:
    """A function giving a traced iteration's crossover and the move its settling time called
    for (:func:`controlagent.agents.memory.direction`), or None when it measured nothing."""
    from controlagent.agents.memory import direction

    problem = _task_problem(task)
    if problem is None:
        return lambda r: None
    stable, req = problem[0].is_stable, problem[1]

    def move(r: dict[str, Any]) -> tuple[float, int] | None:
        m, knobs = r.get("metrics"), r.get("parameter")
        if not isinstance(m, dict) or not isinstance(knobs, list) or not knobs or \
                not isinstance(knobs[0], (int, float)):
            return None
        ts = m.get("settling_time") if m.get("stable") is True else None
        return float(knobs[0]), direction(ts if isinstance(ts, (int, float)) else None, req, stable)

    return move


def refused_target(r: dict[str, Any], moves: Sequence[tuple[float, int]],
                   last: Sequence[float] | None = None) -> bool:
    """Whether a traced answer is no training target: Python could not measure it, a step it
    wrote has a wrong result, it names a bracket that the earlier designs (``moves``) contradict,
    or its steps do not give its knobs (``last``: the knobs measured before), use a number
    from nowhere or move the crossover against the last design's verdict
    (:func:`controlagent.checks.claims.step_defects`)."""
    design = design_text(r.get("parsed"))
    if r.get("error") or slips(design) or false_brackets(design, moves):
        return True
    agent = AGENTS.get(r.get("agent")) if isinstance(r.get("agent"), int) else None
    knobs = knob_values({"parameter": r.get("parameter")}, agent) if agent is not None else None  # as measured
    if knobs is None:
        return False
    messages = r.get("messages")
    prompt = messages[-1].get("content", "") if isinstance(messages, list) and messages and \
        isinstance(messages[-1], dict) else ""
    return bool(step_defects(design, knobs, last, prompt if isinstance(prompt, str) else "",
                             agent.knob_names, STEP_WORDS, STEP_CONSTANTS, moves))


def trajectory_from_trace(path: Path) -> Trajectory | None:
    """One trace file as a trajectory; None when it is unfinished.

    Raises :class:`controlagent.finetune.traces.TraceDefect` (file and line) for a record
    this kit does not write. An answer is a target only when the design the trace measured
    confirms it (:func:`controlagent.finetune.traces.unconfirmed`), at every iteration.
    """
    records = read_records(path)
    finals = [r for r in records if r["kind"] == "final"]
    if not finals:
        return None  # an unfinished trajectory teaches nothing reliable
    ok = bool(finals[-1].get("success")) and verified(records)
    task = _task_key(_task_record(records), path)
    out = []
    iterations = [r for r in records if r["kind"] == "iteration"]
    read_move = _move_reader(_task_record(records))
    problem = _task_problem(_task_record(records))
    moves: list[tuple[float, int]] = []  # the designs measured before the current one
    last: list[float] | None = None  # the knobs of the design measured last
    for r in iterations:
        earlier, before = list(moves), last
        if (move := read_move(r)) is not None:
            moves.append(move)
        if isinstance(r.get("metrics"), dict) and isinstance(r.get("parameter"), list):
            last = r["parameter"]
        if not isinstance(r.get("raw_answer"), str) or not r["raw_answer"]:
            continue
        if r.get("teach") is False:
            continue  # a teacher's deliberate bad start: its prompt-answer pair is not a target
        if unconfirmed(r, problem[0] if problem else None) is not None:
            continue  # its text does not give the design the trace measured (edited after the run?)
        if refused_target(r, earlier, before):
            continue  # a wrong step, a false bracket or an unmeasured answer: not a target
        msgs = [{"role": m["role"], "content": m["content"]} for m in r["messages"]]
        out.append(Example(msgs, r["raw_answer"], task, int(r.get("agent") or 0), int(r.get("iteration") or 0),
                           str(path)))
    perturbed = bool(iterations) and iterations[0].get("teach") is False
    return Trajectory(out, task, len(iterations), perturbed, ok)


def examples_from_trace(path: Path, include_failed: bool = False) -> list[Example]:
    """The examples of one trace file: none when its trajectory failed or did not verify
    (unless `include_failed`)."""
    t = trajectory_from_trace(path)
    return t.examples if t is not None and (t.verified or include_failed) else []


def shortest(trajectories: Iterable[Trajectory]) -> list[Trajectory]:
    """Per task and kind of start, the trajectories of the fewest iterations (ties all kept).

    Several agents or samples that solved the same task teach its shortest solution; a
    teacher's perturbed recovery is kept beside its clean run, since it starts elsewhere.
    """
    groups: dict[tuple[str, bool], list[Trajectory]] = {}
    for t in trajectories:
        groups.setdefault((t.task, t.perturbed), []).append(t)
    out = []
    for group in groups.values():
        best = min(t.iterations for t in group)
        out.extend(t for t in group if t.iterations == best)
    return out


def evaluation_keys() -> dict[str, str]:
    """Content keys of every builtin evaluation task (seed 0, the shipped files, the
    engineering suite, the tuning benchmark) and where each comes from, e.g.
    ``builtin:data first_order_unstable/3``."""
    from controleval.generate import generate
    from controleval.runner import BUILTIN_SEED, load_task_set
    from controleval.tasks import task_key

    sets = [load_task_set("builtin"), load_task_set("engineering"), load_task_set("tuning")]
    out: dict[str, str] = {}
    for ts in sets:
        for tasks in ts.tasks.values():
            for t in tasks:
                out.setdefault(task_key(t)[:16], f"{ts.source} {t.type}/{t.id}")
    for tasks in generate(BUILTIN_SEED).values():
        for t in tasks:
            out.setdefault(task_key(t)[:16], f"generated-seed-{BUILTIN_SEED} {t.type}/{t.id}")
    return out


def check_contamination(trajectories: Iterable[Trajectory]) -> None:
    """Refuse traces of evaluation tasks (matched by plant and requirements, not by name)."""
    held = evaluation_keys()
    for t in trajectories:
        if t.task in held:
            where = t.examples[0].source if t.examples else "a trace"
            raise FinetuneError(f"{where} is a trace of the evaluation task {held[t.task]} (same plant and "
                                f"requirements); training on evaluation tasks is refused: use generated seeds >= 1000")


def dedupe(examples: Iterable[Example]) -> list[Example]:
    """Keep the first of each identical (messages, answer) pair."""
    seen: set[str] = set()
    out = []
    for ex in examples:
        key = json.dumps([ex.messages, ex.answer], sort_keys=True)
        if key not in seen:
            seen.add(key)
            out.append(ex)
    return out


# A rare kind of move is repeated at most this many times by ``--floor``: more copies of a few
# examples teach those examples, not the move.
MAX_REPEAT = 4


def check_balance(cap: int | None, floor: int | None) -> None:
    """Refuse a ``--balance`` or ``--floor`` below 1 (None: not asked for)."""
    for flag, n in (("--balance", cap), ("--floor", floor)):
        if n is not None and n < 1:
            raise FinetuneError(f"{flag} must be at least 1, got {n}")


def balance_moves(examples: Sequence[Example], cap: int | None, seed: int,
                  floor: int | None = None) -> list[Example]:
    """At most ``cap`` examples of each :func:`move_kind` (a seeded draw, order kept), so the
    moves a teacher makes rarely are not drowned by its doublings; with ``floor``, a kind with
    fewer examples is repeated up to ``floor`` (each example at most :data:`MAX_REPEAT` times).

    >>> ex = lambda d: Example([], '{"design": "%s"}' % d, task="t", agent=1, iteration=1, source="s")
    >>> got = balance_moves([ex("slow: 2*3 = 6")] * 5 + [ex("unstable: 3/2 = 1.5")], 2, 0, floor=3)
    >>> sorted(Counter(move_kind(e.answer) for e in got).items())
    [('slow up', 2), ('unstable down', 3)]
    """
    check_balance(cap, floor)
    groups: dict[str, list[int]] = {}
    for i, ex in enumerate(examples):
        groups.setdefault(move_kind(ex.answer), []).append(i)
    rng = random.Random(seed)
    copies: Counter[int] = Counter()
    for idx in groups.values():
        if cap is not None and len(idx) > cap:
            copies.update(rng.sample(idx, cap))
            continue
        copies.update(idx)
        want = min(floor or 0, MAX_REPEAT * len(idx)) - len(idx)
        while want > 0:  # whole extra rounds first, then a seeded draw for the rest
            take = idx if want >= len(idx) else rng.sample(idx, want)
            copies.update(take)
            want -= len(take)
    return [ex for i, ex in enumerate(examples) for _ in range(copies[i])]


def split_by_task(examples: Sequence[Example], validation: float, seed: int) -> tuple[list[Example], list[Example]]:
    """Seeded train/validation split of whole tasks (at least one validation task when there are two)."""
    if not 0 <= validation < 1:
        raise FinetuneError(f"the validation fraction must be in [0, 1), got {validation}")
    tasks = sorted({ex.task for ex in examples})
    random.Random(seed).shuffle(tasks)
    n_val = round(len(tasks) * validation)
    if validation > 0 and n_val == 0 and len(tasks) >= 2:
        n_val = 1
    val_tasks = set(tasks[:n_val])
    return [e for e in examples if e.task not in val_tasks], [e for e in examples if e.task in val_tasks]


def _stats(examples: Sequence[Example]) -> dict[str, Any]:
    n = len(examples)
    return {
        "examples": n,
        "tasks": len({e.task for e in examples}),
        "mean_prompt_chars": (sum(sum(len(m["content"]) for m in e.messages) for e in examples) / n) if n else 0.0,
        "mean_answer_chars": (sum(len(e.answer) for e in examples) / n) if n else 0.0,
        "per_agent": {str(k): v for k, v in sorted(Counter(e.agent for e in examples).items())},
    }


def read_trajectories(files: Sequence[Path], strict: bool = False,
                      warn: Callable[[str], None] | None = None) -> tuple[list[Trajectory], list[str]]:
    """(the finished trajectories of ``files``, one ``FILE:LINE: why`` per malformed trace skipped).

    A trace holding a record this kit does not write is skipped whole (its other records
    cannot be trusted either) with a warning through ``warn`` (default: stderr); with
    ``strict`` the first one stops the build (FinetuneError).
    """
    say = warn or (lambda line: print(line, file=sys.stderr, flush=True))
    finished, skipped = [], []
    for path in files:
        try:
            t = trajectory_from_trace(path)
        except TraceDefect as exc:
            if strict:
                raise FinetuneError(f"{exc} (--strict stops at a malformed trace)") from None
            skipped.append(str(exc))
            say(f"warning: {exc}; this trace is skipped")
            continue
        if t is not None:
            finished.append(t)
    return finished, skipped


def build_dataset(run_dirs: Sequence[str | Path], out: str | Path, *, include_failed: bool = False,
                  validation: float = 0.1, seed: int = 0, keep: str = "shortest",
                  balance: int | None = None, floor: int | None = None, strict: bool = False,
                  warn: Callable[[str], None] | None = None, force: bool = False) -> dict[str, Any]:
    """Write a ``datasets.DatasetDict`` (train, validation) to `out` plus ``out/stats.json``.

    Kept: trajectories that succeeded and that Python verified again from the trace
    (:func:`verified`); with ``keep="shortest"`` (the default) only the shortest per task
    and kind of start (:func:`shortest`). With ``balance``, at most that many training
    examples of each kind of move, and with ``floor`` rare kinds repeated up to that many
    (:func:`balance_moves`; validation keeps every one, once). Traces of evaluation tasks are refused.
    A malformed trace is skipped with a warning, or stops the build with ``strict``
    (:func:`read_trajectories`); ``stats.json`` lists those skipped. An ``out`` holding anything
    is replaced only with ``force`` and only when it is an older build
    (:mod:`controlagent.finetune.dataset_out`).
    """
    if keep not in ("shortest", "all"):
        raise FinetuneError(f"--keep must be 'shortest' or 'all', got {keep!r}")
    check_balance(balance, floor)  # before any trace is read
    dataset_out.check_out(Path(out), force)
    files = trace_files(run_dirs)
    finished, skipped = read_trajectories(files, strict, warn)
    check_contamination(finished)
    good = [t for t in finished if t.verified or include_failed]
    kept = shortest(good) if keep == "shortest" else good
    raw = [ex for t in kept for ex in t.examples]
    examples = dedupe(raw)
    if not examples:
        raise FinetuneError("no usable examples in the traces (no successful, verified trajectory?)")
    train, val = split_by_task(examples, validation, seed)
    moves = Counter(move_kind(e.answer) for e in train)
    if balance is not None or floor is not None:
        train = balance_moves(train, balance, seed, floor)
    stats = {
        "teacher_seeds": teacher_seeds(run_dirs), "protocols": teacher_protocols(run_dirs),
        "trace_files": len(files), "skipped_traces": skipped,
        "trajectories": {"finished": len(finished), "verified": sum(t.verified for t in finished), "kept": len(kept)},
        "keep": keep, "examples_before_dedup": len(raw), "include_failed": include_failed,
        "balance": balance, "floor": floor, "train_moves": {"before": dict(moves.most_common()),
                                            "after": dict(Counter(move_kind(e.answer) for e in train).most_common())},
        "validation_fraction": validation, "seed": seed,
        "sources": sorted({str(Path(d).resolve()) for d in run_dirs}), "per_source": per_source(run_dirs, kept),
        "all": _stats(examples), "train": _stats(train), "validation": _stats(val),
    }
    dataset_out.save(examples_to_dataset(train, val), json.dumps(stats, indent=2) + "\n", Path(out), force)
    return stats


def examples_to_dataset(train: Sequence[Example], val: Sequence[Example]) -> Any:
    """The ``datasets.DatasetDict`` of the two splits (an empty split is left out)."""
    import datasets

    features = datasets.Features({
        "messages": [{"role": datasets.Value("string"), "content": datasets.Value("string")}],
        "task": datasets.Value("string"), "agent": datasets.Value("int64"),
        "iteration": datasets.Value("int64"), "source": datasets.Value("string"),
    })
    return datasets.DatasetDict({
        name: datasets.Dataset.from_dict({k: [e.to_row()[k] for e in part] for k in features}, features=features)
        for name, part in (("train", train), ("validation", val)) if part  # an empty split cannot be reloaded
    })

