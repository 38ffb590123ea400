"""What :func:`controlagent.design` returns: the :class:`Design`, built once the loop has finished.

:func:`design_outcome` turns a finished design loop into a :class:`Design` and writes
``report.md`` and the plots when an output folder is given; :func:`controlagent.design`
and :class:`controlagent.Agent` both end there.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from controlagent.agents.loop import DesignResult
from controlagent.agents.router import Route
from controlagent.control.evaluator import Performance
from controlagent.control.loopshape import Controller
from controlagent.control.plant import Plant
from controlagent.outputs.display import Shown
from controlagent.protocols import DEFAULT
from controlagent.control.requirements import Requirements, Verdict


@dataclass(frozen=True, repr=False)
class Design(Shown):
    """The outcome of :func:`controlagent.design`: the successful controller, or the best failed one and why.

    In a notebook it shows as a table (``_repr_html_``/``_repr_markdown_``): the outcome,
    K(s) and its knobs, the verdict of every requirement and one row per iteration.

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
        Wall seconds of the design loop (routing and model load not included).
    trace : Path or None
        ``trace.jsonl`` in ``out`` (None without ``out``).
    plant, requirements : Plant, Requirements
        What was designed for.
    load_seconds : float
        Model load (and file checks) this call paid for: 0 when the model was loaded already.
    route_seconds : float
        Routing: an LLM call with ``route="llm"``, else a computation (about 0).
    routing : str
        ``"computed"`` or ``"llm"``.
    """

    shown_as: ClassVar[str] = "design"
    success: bool
    agent: int
    iterations: int
    controller: Controller | None
    metrics: Performance | None
    verdicts: dict[str, Verdict]
    reason: str
    tokens: dict[str, int]
    seconds: float
    trace: Path | None
    report: Path | None = None
    plots: dict[str, str] = field(default_factory=dict)
    backend: str = ""
    model: str = ""
    adapter: str | None = None
    protocol: str = DEFAULT.name
    plant: Plant | None = None
    requirements: Requirements | None = None
    route: Route | None = None
    result: DesignResult | None = None
    load_seconds: float = 0.0
    route_seconds: float = 0.0
    routing: str = "computed"

    def plot(self, which: str | None = None, *, pade_order: int = 5) -> Any:
        """The Bode and step pictures of the designed loop, as matplotlib Figures.

        The Bode plot marks the crossover, the measured and the *required* phase margin
        and says PASS or FAIL; the step plot shows the ±2% band and the required
        settling window; an unstable loop is drawn diverging, with a note.

        Parameters
        ----------
        which : {"bode", "step"}, optional
            One picture; None gives both.
        pade_order : int
            Padé order of a delay in the time domain.

        Returns
        -------
        DesignFigures or matplotlib.figure.Figure
            ``DesignFigures(bode, step)`` (a named tuple of Figures, shown side by side in a
            notebook), or the one Figure asked for.

        Examples
        --------
        >>> import controlagent as ca
        >>> d = ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend="expert")
        >>> figs = d.plot()
        >>> type(figs.bode).__mro__[1].__name__, len(figs.step.axes)
        ('Figure', 1)
        """
        from controlagent.outputs.plots import figures_for

        return figures_for(self, which, pade_order)

    def step_response(self, t: Any = None, *, pade_order: int = 5) -> tuple[Any, Any]:
        """Closed-loop unit step response of the design as arrays ``(t, y)``.

        Without ``t`` the horizon covers the settling time and the required window (an
        unstable loop: until it has clearly diverged).

        >>> import controlagent as ca
        >>> t, y = ca.design("5/(s+2)", pm=60, ts=(0.5, 3), backend="expert").step_response()
        >>> t.shape == y.shape, round(float(y[-1]), 3)
        (True, 1.0)
        """
        from controlagent.errors import ControlAgentError
        from controlagent.outputs.plots import step_data

        if self.controller is None or self.metrics is None or self.plant is None:
            raise ControlAgentError("no controller was produced, so there is no step response")
        return step_data(self.plant, self.controller, self.metrics, self.requirements, pade_order, t)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (the one ``controlagent design --json`` prints), with plant and requirements."""
        base = self.result.to_dict() if self.result is not None else {}
        return {**base, "protocol": self.protocol, "backend": self.backend, "model": self.model,
                "adapter": self.adapter,
                "plant": self.plant.to_dict() if self.plant is not None else None,
                "requirements": self.requirements.to_dict() if self.requirements is not None else None,
                "route": self.route.to_dict() if self.route else None, "routing": self.routing,
                "load_seconds": self.load_seconds, "route_seconds": self.route_seconds,
                "trace": str(self.trace) if self.trace else None,
                "report": str(self.report) if self.report else None, "plots": self.plots}


def design_outcome(g: Plant, req: Requirements, rt: Route, result: DesignResult, proposer: Any, protocol: str,
                   out_dir: Path | None, trace_path: Path | None, load_seconds: float, route_seconds: float,
                   routing: str) -> Design:
    """The :class:`Design` of a finished loop, writing ``report.md`` and the plots into ``out_dir``."""
    best = result.best
    controller = best.controller if best is not None else None
    perf = best.performance if best is not None else None
    verdicts = dict(best.assessment.verdicts) if best is not None and best.assessment is not None else {}
    report, plots = (None, {}) if out_dir is None else _write_outputs(out_dir, g, req, rt, result, proposer)
    return Design(result.success, result.agent, result.iterations, controller, perf, verdicts, result.reason,
                  {"prompt": result.prompt_tokens, "completion": result.completion_tokens}, result.seconds,
                  trace_path, report, plots, proposer.backend, proposer.model, proposer.adapter, protocol, g, req, rt,
                  result, load_seconds, route_seconds, routing)


def _write_outputs(out: Path, plant: Plant, req: Requirements, rt: Route, result: DesignResult,
                   proposer: Any) -> tuple[Path, dict[str, str]]:
    """``report.md`` and, when there is a controller, ``bode.png`` and ``step.png``."""
    from controlagent.outputs.report import design_report, metrics_table

    best = result.best
    plots: dict[str, str] = {}
    table = ""
    if best is not None and best.controller is not None and best.performance is not None:
        from controlagent.outputs.plots import design_plots

        table = metrics_table(best.performance, best.assessment.verdicts if best.assessment else {})
        plots = {name: str(p) for name, p in design_plots(plant, best.controller, best.performance, out,
                                                          req).items()}
    from controlagent.outputs.files import write_text

    report = out / "report.md"
    write_text(report, design_report(plant, req, rt, result, proposer.backend, proposer.model, proposer.adapter,
                                     table, plots))
    return report, plots
