"""The library API: :func:`design` a controller, :func:`evaluate` one, in a few lines.

Plants and controllers may be given as text (``"19.95/(s+0.3897)"``), as
``(num, den)`` or ``(num, den, delay)``, as SISO python-control or :mod:`scipy.signal`
systems, or as :class:`~controlagent.plant.Plant` / :class:`~controlagent.loopshape.Controller`.
Results convert back with ``.to_control()`` and ``.to_scipy()``. The CLI commands
``controlagent design`` and ``controlagent evaluate`` are thin layers over these two
functions.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controlagent.agents.loop import DesignResult, LoopOptions, check_protocol
from controlagent.agents.router import Route
from controlagent.analysis import Performance
from controlagent.arguments import design_arguments, requirement_arguments
from controlagent.errors import RequirementsError
from controlagent.loopshape import Controller, as_controller
from controlagent.plant import Plant, as_plant
from controlagent.requirements import Assessment, Requirements, Verdict, assess, parse_ts_window



def requirements(pm: float, ts: tuple[float, float] | str, sse: float | None = None, gm: float | None = None,
                 overshoot: float | None = None) -> Requirements:
    """:class:`Requirements` from the short names; ``ts`` is ``(min, max)`` or ``"min:max"`` in seconds.

    >>> requirements(60, "0.5:3").describe()
    'closed-loop stable, phase margin >= 60 deg, settling time (2%) between 0.5 s and 3 s'
    """
    pm, ts, sse, gm, overshoot = requirement_arguments(pm, ts, sse, gm, overshoot)
    if isinstance(ts, str):
        lo, hi = parse_ts_window(ts)
    else:
        try:
            lo, hi = ts
        except (TypeError, ValueError):
            raise RequirementsError(f"ts must be (min, max) or 'min:max' in seconds, got {ts!r}") from None
    return Requirements(pm, lo, hi, sse, gm, overshoot)


def _requirements(value: Requirements | Mapping[str, Any] | None) -> Requirements | None:
    if value is None or isinstance(value, Requirements):
        return value
    if isinstance(value, Mapping):
        return Requirements.from_dict(dict(value))
    raise TypeError(f"requirements must be a Requirements or a mapping of its fields, not {type(value).__name__!r}")


@dataclass(frozen=True)
class Evaluation:
    """What the evaluator measured for one loop, and the verdicts when requirements were given.

    Attributes
    ----------
    success : bool or None
        Every requirement holds (None when no requirements were given).
    metrics : Performance
        Stability, margins, crossovers, step-response figures (``docs/evaluator.md``).
    verdicts : dict of str to Verdict
        One per requirement (empty without requirements).
    """

    success: bool | None
    plant: Plant
    controller: Controller
    metrics: Performance = field(repr=False)
    requirements: Requirements | None = None
    verdicts: dict[str, Verdict] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (the shape of ``controlagent evaluate --json``, without plots)."""
        return {"success": self.success, "agent": self.plant.agent, "plant": self.plant.to_dict(),
                "controller": {**self.controller.to_dict(), "params": self.controller.params},
                "metrics": self.metrics.to_dict(),
                "verdicts": _verdicts_dict(self.verdicts),
                "requirements": self.requirements.to_dict() if self.requirements else None}


def _verdicts_dict(verdicts: Mapping[str, Verdict]) -> dict[str, Any]:
    return Assessment(all(v.ok for v in verdicts.values()), dict(verdicts)).to_dict()


def evaluate(plant: Any, controller: Any, requirements: Requirements | Mapping[str, Any] | None = None, *,
             delay: float | None = None, pade_order: int = 5) -> Evaluation:
    """Measure the unity-feedback loop of ``plant`` and ``controller``.

    Parameters
    ----------
    plant : str, tuple, Plant, control.TransferFunction or scipy.signal.lti
        The plant (see :func:`controlagent.plant.as_plant`).
    controller : str, tuple, Controller, control.TransferFunction or scipy.signal.lti
        The controller ``K(s)``, e.g. from :func:`controlagent.loopshape.loop_shaping`.
    requirements : Requirements or mapping, optional
        When given, every requirement gets a verdict.
    delay : float, optional
        Plant input delay in seconds, for systems that cannot hold one.
    pade_order : int
        Padé order (1 to 8) of the delay, for the reported closed-loop poles only; margins,
        stability and time figures use the exact delay.

    Returns
    -------
    Evaluation

    Examples
    --------
    >>> import controlagent as ca
    >>> e = ca.evaluate("1/(s+1)", ([2, 2], [1, 0]), ca.Requirements(60, 0.5, 3))
    >>> e.success, round(e.metrics.phase_margin, 3), round(e.metrics.settling_time, 4)
    (True, 90.0, 1.956)
    """
    g = as_plant(plant, delay=delay)
    k = as_controller(controller)
    req = _requirements(requirements)
    from controlagent.analysis import evaluate as measure

    perf = measure(g, k, pade_order=pade_order)
    if req is None:
        return Evaluation(None, g, k, perf)
    result = assess(perf, req)
    return Evaluation(result.success, g, k, perf, req, dict(result.verdicts))


@dataclass(frozen=True)
class Design:
    """The outcome of :func:`design`: the successful controller, or the best failed one and why.

    Attributes
    ----------
    success : bool
    agent : int
        The task-specific agent (1-6) that designed it.
    iterations : int
    controller : Controller or None
        ``controller.to_control()`` gives a python-control transfer function.
    metrics : Performance or None
        The measured closed loop of ``controller``.
    verdicts : dict of str to Verdict
    reason : str
    tokens : dict
        ``{"prompt": n, "completion": m}`` over the whole loop.
    seconds : float
    trace : Path or None
        ``trace.jsonl`` in ``out`` (None without ``out``).
    """

    success: bool
    agent: int
    iterations: int
    controller: Controller | None
    metrics: Performance | None = field(repr=False)
    verdicts: dict[str, Verdict] = field(repr=False)
    reason: str
    tokens: dict[str, int]
    seconds: float
    trace: Path | None
    report: Path | None = None
    plots: dict[str, str] = field(default_factory=dict, repr=False)
    backend: str = ""
    model: str = ""
    adapter: str | None = None
    protocol: str = "assisted"
    plant: Plant | None = field(default=None, repr=False)
    requirements: Requirements | None = field(default=None, repr=False)
    route: Route | None = field(default=None, repr=False)
    result: DesignResult | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (the one ``controlagent design --json`` prints)."""
        base = self.result.to_dict() if self.result is not None else {}
        return {**base, "protocol": self.protocol, "adapter": self.adapter,
                "route": self.route.to_dict() if self.route else None,
                "trace": str(self.trace) if self.trace else None,
                "report": str(self.report) if self.report else None, "plots": self.plots}


def design(
    plant: Any,
    *,
    pm: float,
    ts: tuple[float, float] | str,
    sse: float | None = None,
    gm: float | None = None,
    overshoot: float | None = None,
    protocol: str = "assisted",
    backend: str | None = None,
    model: str | None = None,
    adapter: str | None = None,
    max_iter: int | None = None,
    out: str | Path | None = None,
    progress: Callable[[str], Any] | None = None,
    delay: float | None = None,
    base_url: str | None = None,
    api_key_env: str | None = None,
    seed: int = 0,
    temperature: float | None = None,
    compact: bool | None = None,
    trust_router: bool = False,
) -> Design:
    """Design a controller with an agent (an LLM or the rule-based expert), verified by Python.

    Parameters
    ----------
    plant : str, tuple, Plant, control.TransferFunction or scipy.signal.lti
        The plant (see :func:`controlagent.plant.as_plant`); ``delay`` adds an input delay.
    pm : float
        Minimum phase margin (deg).
    ts : (float, float) or str
        The 2% settling-time window ``(min, max)`` in seconds, or ``"min:max"``.
    sse, gm, overshoot : float, optional
        Maximum unit-step steady-state error, minimum gain margin (dB), maximum overshoot (%).
    protocol : {"assisted", "paper"}
        ``"assisted"`` shows the agent Python's candidate designs; ``"paper"`` does not:
        the model writes every number (``docs/protocols.md``), and the embedded model runs
        the paper specialist unless ``adapter`` says otherwise.
    backend : str, optional
        ``"llamacpp"``, ``"openai"``, ``"expert"`` or a registered plugin; default: the
        config file's, else ``"llamacpp"``. Options a backend cannot use are refused.
    model, adapter, base_url, api_key_env : str, optional
        Backend options (``docs/`` and ``controlagent models list``).
    max_iter : int, optional
        Iteration budget (default: the agent's, 10/20/30).
    out : str or Path, optional
        Folder for ``trace.jsonl``, ``report.md``, ``bode.png`` and ``step.png``;
        without it nothing is written.
    progress : callable, optional
        Called with one line of text per step (routing, each iteration), e.g. ``print``.
    seed, temperature : optional
        Sampling settings of LLM backends.
    compact : bool, optional
        Short prompts (default for local models) or full ones (default for HTTP ones).
    trust_router : bool
        Follow the LLM's routing even when it disagrees with the computed plant class.

    Returns
    -------
    Design

    Examples
    --------
    >>> import controlagent as ca
    >>> d = ca.design("19.95/(s+0.3897)", pm=71.54, ts=(0.005, 3.726), backend="expert")
    >>> d.success, d.agent, d.iterations
    (True, 1, 1)
    >>> d.metrics.phase_margin >= 71.54 and 0.005 <= d.metrics.settling_time <= 3.726
    True
    >>> type(d.controller.to_control()).__name__
    'TransferFunction'
    """
    from controlagent.agents.loop import run_design
    from controlagent.agents.proposers import make_proposer, proposer_kind
    from controlagent.agents.router import route as route_plant
    from controlagent.agents.specs import AGENTS
    from controlagent.llm.base import check_sampling
    from controlagent.memory import describe_attempt
    from controlagent.outputs import prepare_dir
    from controlagent.plant import AGENT_CLASSES
    from controlagent.trace import TraceWriter

    args = design_arguments(dict(pm=pm, ts=ts, sse=sse, gm=gm, overshoot=overshoot, protocol=protocol, backend=backend,
                                 model=model, adapter=adapter, max_iter=max_iter, delay=delay, base_url=base_url,
                                 api_key_env=api_key_env, seed=seed, temperature=temperature, compact=compact,
                                 trust_router=trust_router))
    pm, ts, sse, gm, overshoot, backend, model, adapter = (args[k] for k in (
        "pm", "ts", "sse", "gm", "overshoot", "backend", "model", "adapter"))
    max_iter, delay, base_url, api_key_env, seed, temperature = (args[k] for k in (
        "max_iter", "delay", "base_url", "api_key_env", "seed", "temperature"))
    g = as_plant(plant, delay=delay)
    req = requirements(pm, ts, sse, gm, overshoot)
    check_protocol(protocol)
    if max_iter is not None and (isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    check_sampling(temperature=temperature, seed=seed)
    out_dir = prepare_dir(out, "--out directory") if out is not None else None  # refused before a model loads
    say: Callable[[str], Any] = progress or (lambda line: None)
    kind = proposer_kind(backend)
    if "adapter" in kind.options:
        from controlagent.llm.factory import protocol_adapter

        adapter = protocol_adapter(kind.name, model, adapter, protocol)
    proposer = make_proposer(kind.name, on_load=say, model=model, adapter=adapter, base_url=base_url,
                             api_key_env=api_key_env)
    trace_path = out_dir / "trace.jsonl" if out_dir is not None else None
    try:
        rt = route_plant(g, req, proposer.chat_backend, trust_llm=trust_router, seed=seed)
        if not rt.agreed:
            say(f"router: the LLM chose agent {rt.llm_agent}, the plant is class {rt.computed_agent}; "
                f"using {rt.agent}")
        spec = AGENTS[rt.agent]
        say(f"agent {spec.number} ({AGENT_CLASSES[spec.number]}), budget {max_iter or spec.budget}, {protocol} "
            f"protocol, backend {proposer.backend} ({proposer.model}"
            f"{', adapter ' + proposer.adapter if proposer.adapter else ''})")
        options = LoopOptions(max_iter=max_iter, compact=kind.local if compact is None else compact, seed=seed,
                              temperature=temperature, protocol=protocol)

        def on_iteration(k: int, attempt: Any) -> None:
            say(describe_attempt(k, attempt, spec.knob_names))

        if trace_path is None:
            result = run_design(g, req, proposer, spec, options, on_iteration=on_iteration)
        else:
            trace_path.unlink(missing_ok=True)
            with TraceWriter(trace_path) as tw:
                tw.write("route", task=None, plant=g.to_dict(), requirements=req.to_dict(),
                         backend=proposer.backend, model=proposer.model, protocol=protocol, **rt.to_dict())
                result = run_design(g, req, proposer, spec, options, trace=tw, on_iteration=on_iteration)
    finally:
        proposer.close()
    best = result.best
    controller = best.controller if best is not None else None
    perf = best.performance if best is not None else None
    verdicts = dict(best.assessment.verdicts) if best is not None and best.assessment is not None else {}
    report, plots = (None, {}) if out_dir is None else _write_outputs(out_dir, g, req, rt, result, proposer)
    return Design(result.success, result.agent, result.iterations, controller, perf, verdicts, result.reason,
                  {"prompt": result.prompt_tokens, "completion": result.completion_tokens}, result.seconds,
                  trace_path, report, plots, proposer.backend, proposer.model, proposer.adapter, protocol, g, req, rt,
                  result)


def _write_outputs(out: Path, plant: Plant, req: Requirements, rt: Route, result: DesignResult,
                   proposer: Any) -> tuple[Path, dict[str, str]]:
    """``report.md`` and, when there is a controller, ``bode.png`` and ``step.png``."""
    from controlagent.report import design_report, metrics_table

    best = result.best
    plots: dict[str, str] = {}
    table = ""
    if best is not None and best.controller is not None and best.performance is not None:
        from controlagent.plots import design_plots

        table = metrics_table(best.performance, best.assessment.verdicts if best.assessment else {})
        plots = {name: str(p) for name, p in design_plots(plant, best.controller, best.performance, out,
                                                          req).items()}
    from controlagent.outputs import write_text

    report = out / "report.md"
    write_text(report, design_report(plant, req, rt, result, proposer.backend, proposer.model, proposer.adapter,
                                     table, plots))
    return report, plots
