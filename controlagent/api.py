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

from controlagent.analysis import Performance
from controlagent.arguments import design_arguments
from controlagent.errors import ControlAgentError
from controlagent.loopshape import Controller, as_controller
from controlagent.outcome import Design
from controlagent.plant import Plant, as_plant
from controlagent.protocols import check_protocol
from controlagent.requirements import Assessment, Requirements, Verdict, assess, requirements, requirements_from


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

    def __repr__(self) -> str:
        from controlagent.display import evaluation_repr

        return evaluation_repr(self)

    def _repr_html_(self) -> str:
        from controlagent.display import evaluation_html

        return evaluation_html(self)

    def _repr_markdown_(self) -> str:
        from controlagent.display import evaluation_markdown

        return evaluation_markdown(self)

    def plot(self, which: str | None = None, *, pade_order: int = 5) -> Any:
        """The Bode and step pictures (matplotlib Figures); ``which="bode"`` or ``"step"`` for one.

        Returns a ``DesignFigures(bode, step)`` named tuple, or the one Figure asked for.
        """
        from controlagent.plots import figures_for

        return figures_for(self, which, pade_order)

    def step_response(self, t: Any = None, *, pade_order: int = 5) -> tuple[Any, Any]:
        """Closed-loop unit step response as arrays ``(t, y)`` (diverging when the loop is unstable)."""
        from controlagent.plots import step_data

        return step_data(self.plant, self.controller, self.metrics, self.requirements, pade_order, t)

    def save_plots(self, folder: str | Path) -> dict[str, str]:
        """Write ``bode.png`` and ``step.png`` into ``folder`` (``controlagent evaluate --plot``); their paths by name."""
        from controlagent.plots import design_plots

        return {name: str(p) for name, p in design_plots(self.plant, self.controller, self.metrics, Path(folder),
                                                         self.requirements).items()}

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
             pm: float | None = None, ts: tuple[float, float] | str | None = None, sse: float | None = None,
             gm: float | None = None, overshoot: float | None = None,
             delay: float | None = None, pade_order: int = 5) -> Evaluation:
    """Measure the unity-feedback loop of ``plant`` and ``controller``.

    Parameters
    ----------
    plant : str, tuple, Plant, control.TransferFunction or scipy.signal.lti
        The plant (see :func:`controlagent.plant.as_plant`).
    controller : str, tuple, Controller, control.TransferFunction or scipy.signal.lti
        The controller ``K(s)``, e.g. from :func:`controlagent.loopshape.loop_shaping`.
    requirements : Requirements or mapping, optional
        When given, every requirement gets a verdict. A mapping may use the short names
        (``{"pm": 60, "ts": (1, 3)}``) or the :class:`Requirements` field names.
    pm, ts, sse, gm, overshoot : optional
        The requirements as keywords instead (as in :func:`design`): ``pm=60, ts=(1, 3)``.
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
    >>> ca.evaluate("1/(s+1)", "2(s+1)/s", pm=60, ts=(0.5, 3))
    Evaluation(success=True, K(s)='(2s + 2)/(s)', stable=True, PM=90 deg, Ts=1.956 s)
    """
    g = as_plant(plant, delay=delay)
    k = as_controller(controller)
    req = requirements_from(requirements, pm=pm, ts=ts, sse=sse, gm=gm, overshoot=overshoot)
    from controlagent.analysis import evaluate as measure

    perf = measure(g, k, pade_order=pade_order)
    if req is None:
        return Evaluation(None, g, k, perf)
    result = assess(perf, req)
    return Evaluation(result.success, g, k, perf, req, dict(result.verdicts))


def design(
    plant: Any,
    *,
    pm: float,
    ts: tuple[float, float] | str,
    sse: float | None = None,
    gm: float | None = None,
    overshoot: float | None = None,
    protocol: str | None = None,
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
    route: str | None = None,
    trust_router: bool = False,
    n_threads: int | None = None,
) -> Design:
    """Design a controller with an agent (an LLM or a rule-based engineer), verified by Python.

    The backend stays loaded after the call: later calls with the same backend, model,
    adapter and protocol reuse it (:func:`controlagent.close` frees it; a
    :class:`controlagent.Agent` holds one explicitly).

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
    protocol : {"assisted", "paper"}, optional
        ``"assisted"`` shows the agent Python's candidate designs; ``"paper"`` does not:
        the model writes every number (``docs/protocols.md``), and the embedded model runs
        the paper specialist unless ``adapter`` says otherwise. Default: ``"assisted"``,
        or ``"paper"`` for a backend that runs only there.
    backend : str, optional
        Who designs; default: the config file's, else ``"llamacpp"``:

        * ``"llamacpp"``: the embedded SmolLM2-135M with the protocol's shipped adapter;
        * ``"openai"``: any OpenAI-compatible server (``base_url``, ``model``, ``api_key_env``);
        * ``"expert"``: the deterministic rule-based engineer (both protocols);
        * ``"stepwise"``: the paper specialist's teacher rule (paper protocol only);
        * ``"hand-rule"``: the crude floor rule (paper protocol only);
        * a registered plugin name.

        Options a backend cannot use, and a protocol it does not run in, are refused.
    model, adapter, base_url, api_key_env : str, optional
        Backend options (``docs/`` and ``controlagent models list``).
    max_iter : int, optional
        Iteration budget (default: the agent's, 10/20/30).
    out : str or Path, optional
        Folder for ``trace.jsonl``, ``report.md``, ``bode.png`` and ``step.png``;
        without it nothing is written.
    progress : callable, optional
        Called with one line of text per step (loading, routing, each iteration), e.g. ``print``.
    seed, temperature : optional
        Sampling settings of LLM backends.
    compact : bool, optional
        Short prompts (default for local models) or full ones (default for HTTP ones).
    route : {"computed", "llm"}, optional
        How the task-specific agent is chosen: from the plant's poles, order and delay
        (default for the embedded model and the rules), or by asking the LLM, cross-checked
        by that computation (default for HTTP models). The trace records both.
    trust_router : bool
        Follow the LLM's routing even when it disagrees with the computed plant class
        (implies ``route="llm"``).
    n_threads : int, optional
        CPU threads of the embedded model (default: the config file's ``n_threads``, else
        the physical cores); on a machine whose cores other processes keep busy, 1 can be
        several times faster.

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
    from controlagent.llm.base import check_sampling
    from controlagent.outputs import prepare_dir, remove_if_empty
    from controlagent.agents.proposers import proposer_kind
    from controlagent.session import cached_agent, default_protocol

    args = design_arguments(dict(pm=pm, ts=ts, sse=sse, gm=gm, overshoot=overshoot, protocol=protocol, backend=backend,
                                 model=model, adapter=adapter, max_iter=max_iter, delay=delay, base_url=base_url,
                                 api_key_env=api_key_env, seed=seed, temperature=temperature, compact=compact,
                                 trust_router=trust_router))
    pm, ts, sse, gm, overshoot, backend, model, adapter = (args[k] for k in (
        "pm", "ts", "sse", "gm", "overshoot", "backend", "model", "adapter"))
    max_iter, delay, base_url, api_key_env, seed, temperature = (args[k] for k in (
        "max_iter", "delay", "base_url", "api_key_env", "seed", "temperature"))
    protocol = default_protocol(proposer_kind(backend)) if protocol is None else protocol
    as_plant(plant, delay=delay)  # everything the caller typed is checked before a model loads
    requirements(pm, ts, sse, gm, overshoot)
    check_protocol(protocol)
    if max_iter is not None and (isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1):
        raise ControlAgentError(f"max_iter must be a positive integer, got {max_iter!r}")
    check_sampling(temperature=temperature, seed=seed)
    created = out is not None and not (Path(out).exists() or Path(out).is_symlink())
    if out is not None:
        prepare_dir(out, "--out directory")
    try:
        agent = cached_agent(backend, protocol, progress, model=model, adapter=adapter, base_url=base_url,
                             api_key_env=api_key_env, n_threads=n_threads)
    except BaseException:
        if created:
            remove_if_empty(out)  # a model that never loaded leaves no empty folder behind
        raise
    return agent.design(plant, pm=pm, ts=ts, sse=sse, gm=gm, overshoot=overshoot, max_iter=max_iter, out=out,
                        progress=progress, delay=delay, seed=seed, temperature=temperature, compact=compact,
                        route=route, trust_router=trust_router)


