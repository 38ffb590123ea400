"""The library API: :func:`design` a controller, :func:`evaluate` one, in a few lines.

Plants and controllers may be given as text (``"19.95/(s+0.3897)"``), as
``(num, den)`` or ``(num, den, delay)``, as SISO python-control or :mod:`scipy.signal`
systems, or as :class:`~controlagent.control.plant.Plant` / :class:`~controlagent.control.loopshape.Controller`.
Results convert back with ``.to_control()`` and ``.to_scipy()``. The CLI commands
``controlagent design`` and ``controlagent evaluate`` are thin layers over these two
functions.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from controlagent.control.evaluator import Performance
from controlagent.control.loopshape import Controller, as_controller
from controlagent.outcome import Design
from controlagent.outputs.display import Shown
from controlagent.request import BackendChoice, DesignRequest, backend_choice, design_request
from controlagent.control.plant import Plant, as_plant
from controlagent.control.requirements import Assessment, Requirements, Verdict, assess, requirements_from


@dataclass(frozen=True, repr=False)
class Evaluation(Shown):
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

    shown_as: ClassVar[str] = "evaluation"
    success: bool | None
    plant: Plant
    controller: Controller
    metrics: Performance = field(repr=False)
    requirements: Requirements | None = None
    verdicts: dict[str, Verdict] = field(default_factory=dict, repr=False)

    def plot(self, which: str | None = None, *, pade_order: int = 5) -> Any:
        """The Bode and step pictures (matplotlib Figures); ``which="bode"`` or ``"step"`` for one.

        Returns a ``DesignFigures(bode, step)`` named tuple, or the one Figure asked for.
        """
        from controlagent.outputs.plots import figures_for

        return figures_for(self, which, pade_order)

    def step_response(self, t: Any = None, *, pade_order: int = 5) -> tuple[Any, Any]:
        """Closed-loop unit step response as arrays ``(t, y)`` (diverging when the loop is unstable)."""
        from controlagent.outputs.plots import step_data

        return step_data(self.plant, self.controller, self.metrics, self.requirements, pade_order, t)

    def save_plots(self, folder: str | Path) -> dict[str, str]:
        """Write ``bode.png`` and ``step.png`` into ``folder`` (``controlagent evaluate --plot``); their paths by name."""
        from controlagent.outputs.plots import design_plots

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
        The plant (see :func:`controlagent.control.plant.as_plant`).
    controller : str, tuple, Controller, control.TransferFunction or scipy.signal.lti
        The controller ``K(s)``, e.g. from :func:`controlagent.control.loopshape.loop_shaping`.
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
    from controlagent.control.evaluator import measure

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
        The plant (see :func:`controlagent.control.plant.as_plant`); ``delay`` adds an input delay.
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
    request = design_request(plant, pm=pm, ts=ts, sse=sse, gm=gm, overshoot=overshoot, delay=delay, max_iter=max_iter,
                             seed=seed, temperature=temperature, compact=compact, route=route, trust_router=trust_router)
    choice = backend_choice(backend, protocol=protocol, model=model, adapter=adapter, base_url=base_url,
                            api_key_env=api_key_env, n_threads=n_threads)
    return run(request, choice, out=out, progress=progress)


def run(request: DesignRequest, choice: BackendChoice | None = None, *, out: str | Path | None = None,
        progress: Callable[[str], Any] | None = None) -> Design:
    """Design for a checked :class:`~controlagent.request.DesignRequest` with the chosen backend.

    :func:`design` and ``controlagent design`` end here once their arguments are checked;
    the backend loads (or is reused from the cache) only after the output folder is ready.
    """
    from controlagent.agents.proposers import proposer_kind
    from controlagent.outputs.files import prepare_dir, remove_if_empty
    from controlagent.session import cached_agent, default_protocol

    choice = BackendChoice() if choice is None else choice
    protocol = default_protocol(proposer_kind(choice.backend)) if choice.protocol is None else choice.protocol
    created = out is not None and not (Path(out).exists() or Path(out).is_symlink())
    if out is not None:
        prepare_dir(out, "--out directory")
    try:
        agent = cached_agent(choice.backend, protocol, progress, **choice.loader_options())
    except BaseException:
        if created:
            remove_if_empty(out)  # a model that never loaded leaves no empty folder behind
        raise
    return agent.run(request, out=out, progress=progress)
