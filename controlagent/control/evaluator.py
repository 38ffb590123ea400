"""The Python computation agent: the truth about a closed loop ``L = G K``.

:func:`measure` reports stability, margins, crossovers, and step-response figures.

* **Margins** come from the exact frequency response (:mod:`controlagent.control.margins`). Gain crossovers are the positive
  real roots of ``|N(jw)|^2 - |D(jw)|^2`` (a polynomial, so none is missed near a lightly
  damped resonance; a grid scan cross-checks); phase crossovers of a rational loop are
  the roots of ``Im(N(jw) conj(D(jw)))``. With a delay the phase is ``arg L - w tau``
  exactly, and its crossings of -180 deg (mod 360) are bracketed on the continuous
  (unwrapped) phase and solved with Brent's method.
* **Phase margin convention** (python-control's ``margin()``, used by the paper): each
  crossover gives ``PM = 180 + arg L(jwc)`` wrapped into [-180, 180); the reported one is
  the smallest in magnitude, with its sign. **Gain margin**: the smallest gain increase
  that reaches -1, in dB, at the phase crossover where ``|L| < 1``; ``inf`` when no gain
  increase destabilises. A gain *reduction* margin is reported separately.
* **Step response** comes from :mod:`controlagent.control.response`: a state-space realisation
  of plant and controller sampled with matrix exponentials (exact for a rational loop;
  the method of steps with the exact delay otherwise), run until the response is shown
  settled. A Padé model (order ``pade_order``) only supplies the reported closed-loop
  poles and the time scales of a delayed loop's steps.
* Unstable designs get ``stable=False`` and ``None`` for time figures; a stable design
  whose figures could not be measured within the documented bounds gets ``None`` and the
  reason in ``unmeasured`` (never "never settles"). A NaN is never reported as a number.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controlagent.control._blas import single_thread_blas
from controlagent.control import response
from controlagent.errors import ControlAgentError, EvaluationError
from controlagent.catalog.limits import MAX_PADE_ORDER
from controlagent.control.loopshape import Controller
from controlagent.control.margins import Loop, margins
from controlagent.control.plant import Plant
from controlagent.control.rational import lpad, pade, trim
from controlagent.control.response import StepResponse

_INF = float("inf")
#: Most points on the argument-principle contour of a delayed loop (bounds its time and memory).
_MAX_CONTOUR = 2_000_000


@dataclass(frozen=True)
class Performance:
    """Everything the computation agent measured for one design.

    Margins are in degrees / dB, frequencies in rad/s, times in s, overshoot in %.
    ``None`` means "not defined for this design" (e.g. settling time of an unstable
    loop); ``inf`` means "unbounded" (e.g. no phase crossover, hence infinite gain margin).
    """

    stable: bool
    phase_margin: float
    gain_margin: float
    gain_crossover: float | None
    phase_crossover: float | None
    settling_time: float | None
    overshoot: float | None
    rise_time: float | None
    steadystate_error: float | None
    closed_loop_poles: tuple[complex, ...]
    gain_margin_lower: float = -_INF
    gain_crossovers: tuple[float, ...] = ()
    phase_margins: tuple[float, ...] = ()
    phase_crossovers: tuple[float, ...] = ()
    time_model: str = "exact"
    notes: tuple[str, ...] = field(default_factory=tuple)
    unmeasured: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict: ``inf`` becomes the string ``"inf"``, poles become ``[re, im]``."""
        def num(x: float | None) -> float | str | None:
            if x is None:
                return None
            if math.isinf(x):
                return "inf" if x > 0 else "-inf"
            return float(x)

        return {
            "stable": self.stable,
            "phase_margin": num(self.phase_margin),
            "gain_margin": num(self.gain_margin),
            "gain_margin_lower": num(self.gain_margin_lower),
            "gain_crossover": num(self.gain_crossover),
            "phase_crossover": num(self.phase_crossover),
            "settling_time": num(self.settling_time),
            "overshoot": num(self.overshoot),
            "rise_time": num(self.rise_time),
            "steadystate_error": num(self.steadystate_error),
            "closed_loop_poles": [[float(p.real), float(p.imag)] for p in self.closed_loop_poles],
            "gain_crossovers": [float(w) for w in self.gain_crossovers],
            "phase_margins": [float(p) for p in self.phase_margins],
            "phase_crossovers": [float(w) for w in self.phase_crossovers],
            "time_model": self.time_model,
            "notes": list(self.notes),
            "unmeasured": self.unmeasured,
        }


# --------------------------------------------------------------------------- polynomials


def _clean(p: np.ndarray, rel: float = 1e-14) -> np.ndarray:
    """Zero coefficients negligible next to the largest one, then drop leading zeros."""
    p = np.asarray(p, dtype=float)
    big = np.max(np.abs(p)) if p.size else 0.0
    return trim(np.where(np.abs(p) < rel * big, 0.0, p))


# --------------------------------------------------------------------------- frequency domain


# --------------------------------------------------------------------------- stability

def delay_rhp_roots(num: np.ndarray, den: np.ndarray, delay: float) -> int | None:
    """Right-half-plane roots of ``den(s) + num(s) exp(-delay s)``, counted exactly.

    The argument principle on the boundary of the half-disk ``Re s >= 0, |s| <= R``:
    ``R`` is taken where ``|num/den| < 1/2`` on the arc, so no root lies outside (there
    ``|den| > |num e^{-s delay}|``). The contour is sampled adaptively until every
    step turns the phase by less than 30 degrees. Returns None for a neutral loop
    (``|L(inf)| >= 1/2``), where no such R exists, or a root on the axis itself.
    """
    roots = [abs(r) for p in (num, den) if len(trim(p)) > 1 for r in np.roots(trim(p))]
    radius = 4.0 * max([1.0, 4.0 / delay, *roots])
    for _ in range(12):
        theta = np.linspace(-np.pi / 2, np.pi / 2, 181)
        arc = radius * np.exp(1j * theta)
        if np.max(np.abs(np.polyval(num, arc) / np.polyval(den, arc))) < 0.5:
            break
        radius *= 4.0
    else:
        return None

    def f(s: np.ndarray) -> np.ndarray:
        return np.polyval(den, s) + np.polyval(num, s) * np.exp(-s * delay)

    n_axis = int(min(200_000, 8 * radius * delay / np.pi + 300))
    w = np.concatenate([-radius * np.geomspace(1, 1e-9, 120), np.linspace(-radius, radius, n_axis),
                        radius * np.geomspace(1e-9, 1, 120)])
    axis = 1j * np.unique(w)[::-1]
    path = np.concatenate([radius * np.exp(1j * theta), axis])
    vals = f(path)
    for _ in range(30):
        if np.any(vals == 0):
            return None
        steps = np.angle(vals[1:] / vals[:-1])
        coarse = np.flatnonzero(np.abs(steps) > np.pi / 6)
        if coarse.size == 0:
            break
        if path.size + coarse.size > _MAX_CONTOUR:
            raise EvaluationError(f"the exact stability count of this delayed loop needs more than {_MAX_CONTOUR} "
                                  "contour points; its dynamics are far too fast for its delay")
        mids = (path[coarse] + path[coarse + 1]) / 2
        path = np.insert(path, coarse + 1, mids)
        vals = np.insert(vals, coarse + 1, f(mids))
    else:
        return None
    turns = float(np.sum(np.angle(vals[1:] / vals[:-1])) + np.angle(vals[0] / vals[-1])) / (2 * np.pi)
    count = round(turns)
    return count if abs(turns - count) < 1e-3 else None


# --------------------------------------------------------------------------- the evaluator

def closed_loop(plant: Plant, controller: Controller, pade_order: int = 5) -> tuple[np.ndarray, np.ndarray, str]:
    """Closed-loop ``T = L/(1+L)`` as (num, den); a delay is replaced by its Padé model."""
    n = np.convolve(plant.num, controller.num)
    d = np.convolve(plant.den, controller.den)
    model = "exact"
    if plant.delay:
        pn, pd = pade(plant.delay, pade_order)
        n, d = np.convolve(n, pn), np.convolve(d, pd)
        model = f"pade-{pade_order}"
    n, d = _clean(n), _clean(d)
    size = max(n.size, d.size)
    char = lpad(d, size) + lpad(n, size)
    return n, _clean(char), model


def _guarded(fn):  # type: ignore[no-untyped-def]
    """Report a numerical breakdown of the evaluator as an :class:`EvaluationError`."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with np.errstate(all="ignore"):
                return fn(*args, **kwargs)
        except ControlAgentError:
            raise
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            raise EvaluationError(f"the loop cannot be evaluated numerically ({type(exc).__name__}: {exc}); "
                                  "its coefficients span too many orders of magnitude") from None

    return wrapper


@_guarded
def measure(
    plant: Plant, controller: Controller, pade_order: int = 5, stability_margin: float = 0.0
) -> Performance:
    """Measure the unity-feedback loop of ``plant`` and ``controller``.

    Parameters
    ----------
    pade_order : int
        Order (1 to ``MAX_PADE_ORDER``) of the Padé model of a plant delay, used only for
        the reported closed-loop poles and a first guess of the settling horizon. Margins,
        stability and the time figures always use the exact delay.
    stability_margin : float
        Closed-loop poles must satisfy ``Re(p) < -stability_margin`` (the paper uses 0.01).

    Examples
    --------
    First-order plant with a PI whose zero cancels the pole: ``L = 2/s``, so
    PM = 90 deg, crossover 2 rad/s and Ts = ln(50)/2.

    >>> from controlagent.control.plant import parse_plant
    >>> perf = measure(parse_plant("1/(s+1)"), Controller.from_coeffs([2, 2], [1, 0]))
    >>> round(perf.phase_margin, 6), round(perf.gain_crossover, 6), round(perf.settling_time, 6)
    (90.0, 2.0, 1.956012)
    """
    if isinstance(pade_order, bool) or not isinstance(pade_order, int) or not 1 <= pade_order <= MAX_PADE_ORDER:
        raise EvaluationError(f"the Padé order must be an integer from 1 to {MAX_PADE_ORDER}; got {pade_order!r}")
    with single_thread_blas():
        return _evaluate(plant, controller, pade_order, stability_margin)


def _evaluate(plant: Plant, controller: Controller, pade_order: int, stability_margin: float) -> Performance:
    loop = Loop(_clean(np.convolve(plant.num, controller.num)), _clean(np.convolve(plant.den, controller.den)),
                 plant.delay)
    m = margins(loop, [controller.params.get("omega_L", 0.0)])
    num, char, model = closed_loop(plant, controller, pade_order)
    notes: list[str] = []
    char_t = trim(char)
    if char_t.size < 2 or char_t.size < trim(num).size:
        notes.append("ill-posed loop: 1 + L(s) vanishes at infinite frequency")
        return Performance(False, **_margin_fields(m), settling_time=None, overshoot=None, rise_time=None,
                           steadystate_error=None, closed_loop_poles=(), time_model=model, notes=tuple(notes))
    poles = np.roots(char_t)
    stable = bool(np.all(poles.real < -stability_margin))
    cl_poles = tuple(complex(p) for p in sorted(poles, key=lambda p: (p.real, p.imag)))
    if plant.delay:
        rhp = delay_rhp_roots(loop.num, loop.den, plant.delay)
        if rhp is None:
            stable = False
            notes.append("the exact delayed loop has a root on (or too close to) the imaginary axis")
        elif rhp > 0:
            if stable:
                notes.append(f"the Padé-{pade_order} model looks stable, but the exact delayed loop has "
                             f"{rhp} right-half-plane root(s)")
            stable = False
        elif np.any(poles.real >= 0):
            notes.append(f"the exact delayed loop is stable but its Padé-{pade_order} model is not "
                         "(an artefact of the rational model; the time figures use the exact delay)")
            stable = bool(stability_margin <= 0)
    if not stable:
        worst = max(poles.real)
        notes.append(f"closed loop unstable: a pole of the {model} model has real part {worst:.4g}")
        return Performance(False, **_margin_fields(m), settling_time=None, overshoot=None, rise_time=None,
                           steadystate_error=None, closed_loop_poles=cl_poles, time_model=model, notes=tuple(notes))
    l0 = response.dc_gain(loop.num, loop.den)
    sse = 0.0 if math.isinf(l0) else abs(1.0 / (1.0 + l0))
    times: dict[str, float | None] = {"settling_time": None, "overshoot": None, "rise_time": None}
    unmeasured = None
    if l0 == 0:
        notes.append("the closed loop has zero DC gain: the output does not follow a step")
    else:
        fig = response.figures(_response(plant, controller))
        times = {"settling_time": fig.settling_time, "overshoot": fig.overshoot, "rise_time": fig.rise_time}
        if fig.unknown:
            notes.append(fig.unknown)
            unmeasured = fig.unknown
    return Performance(True, **_margin_fields(m), **times, steadystate_error=float(sse),
                       closed_loop_poles=cl_poles, time_model="exact", notes=tuple(notes), unmeasured=unmeasured)


def step_response(plant: Plant, controller: Controller, t_end: float) -> StepResponse | None:
    """The closed loop's unit step response over ``[0, t_end]``, also of an unstable loop
    (:func:`controlagent.control.response.step_response`); None for an ill-posed loop."""
    num, char, _ = closed_loop(plant, controller)
    char = trim(char)
    if char.size < 2 or char.size < trim(num).size:
        return None
    return _response(plant, controller, t_end)


def _response(plant: Plant, controller: Controller, t_end: float | None = None) -> StepResponse:
    return response.step_response(plant.num, plant.den, controller.num, controller.den, plant.delay, t_end=t_end)


def final_value(plant: Plant, controller: Controller) -> float:
    """The closed loop's final value for a unit step (:func:`controlagent.control.response.final_value`)."""
    return response.final_value(plant.num, plant.den, controller.num, controller.den)


def _margin_fields(m: dict[str, Any]) -> dict[str, Any]:
    return {k: m[k] for k in ("phase_margin", "gain_margin", "gain_crossover", "phase_crossover",
                              "gain_margin_lower", "gain_crossovers", "phase_margins", "phase_crossovers")}
