"""The Python computation agent: the truth about a closed loop ``L = G K``.

:func:`evaluate` reports stability, margins, crossovers, and step-response figures.

* **Margins** come from the exact frequency response (:mod:`controlagent.margins`). Gain crossovers are the positive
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
* **Step response** uses the exact modal expansion ``y(t) = y_ss + sum r_i exp(p_i t)``.
  The bound ``|y - y_ss| <= sum |r_i| exp(Re(p_i) t)`` gives a horizon after which the
  response provably stays inside the 2% band, so no slow mode (a PI tail) is cut off and
  the settling time is found exactly (Brent on the last band exit), not on a grid.
  With a delay the time figures come from the exact delay instead
  (:mod:`controlagent.delayed`, the method of steps); a Padé model (order ``pade_order``)
  only supplies the reported closed-loop poles and a first guess of the horizon.
* Unstable or non-settling designs get ``stable=False`` and ``None`` for time figures;
  a NaN is never reported as a number.
"""

from __future__ import annotations

import cmath
import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controlagent._blas import single_thread_blas
from controlagent.delayed import cross_time
from controlagent.errors import ControlAgentError, EvaluationError
from controlagent.limits import MAX_PADE_ORDER
from controlagent.loopshape import Controller
from controlagent.margins import Loop, brentq, margins
from controlagent.plant import Plant
from controlagent.rational import lpad, pade, separate_poles, trim

SETTLING_BAND = 0.02


_INF = float("inf")
_MAX_POINTS = 200_000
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
        }


# --------------------------------------------------------------------------- polynomials


def _clean(p: np.ndarray, rel: float = 1e-14) -> np.ndarray:
    """Zero coefficients negligible next to the largest one, then drop leading zeros."""
    p = np.asarray(p, dtype=float)
    big = np.max(np.abs(p)) if p.size else 0.0
    return trim(np.where(np.abs(p) < rel * big, 0.0, p))


# --------------------------------------------------------------------------- frequency domain


# --------------------------------------------------------------------------- time domain

@dataclass(frozen=True)
class StepResponse:
    """Closed-loop unit step response in modal form ``y(t) = y_ss + Re(sum r_i e^{p_i t})``."""

    final_value: float
    poles: np.ndarray
    residues: np.ndarray

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        modes = np.exp(np.multiply.outer(t, self.poles)) @ self.residues
        return self.final_value + modes.real

    def at(self, t: float) -> float:
        """Scalar evaluation (fast path for root finding)."""
        acc = 0j
        for p, r in zip(self._p, self._r):  # type: ignore[attr-defined]
            acc += r * cmath.exp(p * t)
        return self.final_value + acc.real

    def slope_at(self, t: float) -> float:
        """dy/dt at one time (exact, from the modal form): locates the peak."""
        acc = 0j
        for p, r in zip(self._p, self._r):  # type: ignore[attr-defined]
            acc += r * p * cmath.exp(p * t)
        return acc.real

    def __post_init__(self) -> None:
        object.__setattr__(self, "_p", [complex(p) for p in self.poles])
        object.__setattr__(self, "_r", [complex(r) for r in self.residues])

    def horizon(self, band: float) -> float:
        """Time after which ``|y - y_ss| < band`` is guaranteed by the modal bound."""
        n = len(self.poles)
        t = 0.0
        for p, r in zip(self.poles, self.residues):
            a = abs(r)
            if a > 0 and 2 * n * a > band:
                t = max(t, math.log(2 * n * a / band) / -p.real)
        return t

    def grid(self, t_end: float, min_points: int = 200) -> np.ndarray:
        """Time grid on [0, t_end], fine enough for every mode while it still matters."""
        band_amp = SETTLING_BAND * max(abs(self.final_value), 1e-300)
        n = len(self.poles)
        lives = []
        for p, r in zip(self.poles, self.residues):
            a = abs(r)
            life = math.log(2 * n * a / band_amp) / -p.real if a > 0 and 2 * n * a > band_amp else 0.0
            lives.append((min(life, t_end), 0.1 / max(abs(p), 1e-300)))
        edges = sorted({0.0, t_end, *(life for life, _ in lives)})
        pieces = [np.linspace(0.0, t_end, min_points)]
        budget = _MAX_POINTS
        for a, b in zip(edges[:-1], edges[1:]):
            dts = [dt for life, dt in lives if life >= b]
            if not dts or b <= a:
                continue
            count = min(budget, int(math.ceil((b - a) / min(dts))) + 1)
            budget -= count
            pieces.append(np.linspace(a, b, max(count, 2)))
        return np.unique(np.concatenate(pieces))


def _step_response(num: np.ndarray, den: np.ndarray, poles: np.ndarray) -> StepResponse:
    """Modal expansion of the unit step response of ``num/den`` at the given poles."""
    y_ss = float(np.polyval(num, 0.0) / np.polyval(den, 0.0))
    split = separate_poles(poles)
    if split is not None:
        den = np.real(np.poly(split)) * den[0]
        poles = split
    residues = np.polyval(num, poles) / (poles * np.polyval(np.polyder(den), poles))
    return StepResponse(y_ss, poles, residues)


def step_metrics(resp: StepResponse, band: float = SETTLING_BAND) -> dict[str, float | None]:
    """Settling time (exact last exit from the band), overshoot (%) and 10-90% rise time."""
    y_ss = resp.final_value
    if y_ss == 0 or not math.isfinite(y_ss):
        return {"settling_time": None, "overshoot": None, "rise_time": None}
    band_amp = band * abs(y_ss)
    t_end = max(resp.horizon(band_amp), 1e-12)
    t = resp.grid(t_end)
    y = resp(t)
    err = np.abs(y - y_ss)
    outside = np.flatnonzero(err > band_amp)
    if outside.size == 0:
        ts = 0.0
    else:
        k = outside[-1]
        if k + 1 >= len(t):
            ts = float(t[-1])
        else:
            def f(x: float) -> float:
                return abs(resp.at(x) - y_ss) - band_amp
            ts = brentq(f, t[k], t[k + 1], xtol=1e-13 * max(t[k + 1], 1e-300), rtol=1e-12)
    sgn = 1.0 if y_ss > 0 else -1.0
    ys = sgn * y
    i = int(np.argmax(ys))
    peak = ys[i]
    if 0 < i < len(t) - 1:
        a, b = t[i - 1], t[i + 1]
        if sgn * resp.slope_at(a) > 0 > sgn * resp.slope_at(b):
            tp = brentq(resp.slope_at, a, b, xtol=1e-14 * b, rtol=1e-13)
            peak = max(peak, sgn * resp.at(tp))
    overshoot = max(0.0, (peak / abs(y_ss) - 1.0) * 100.0)
    rise = None
    lo_idx = np.flatnonzero(ys >= 0.1 * abs(y_ss))
    hi_idx = np.flatnonzero(ys >= 0.9 * abs(y_ss))
    if lo_idx.size and hi_idx.size:
        rise = cross_time(t, ys, lo_idx[0], 0.1 * abs(y_ss))
        rise = cross_time(t, ys, hi_idx[0], 0.9 * abs(y_ss)) - rise
    return {"settling_time": float(ts), "overshoot": float(overshoot), "rise_time": None if rise is None else float(rise)}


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
def evaluate(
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

    >>> from controlagent.plant import parse_plant
    >>> perf = evaluate(parse_plant("1/(s+1)"), Controller.from_coeffs([2, 2], [1, 0]))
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
    l0 = _dc_loop_gain(loop)
    sse = 0.0 if math.isinf(l0) else abs(1.0 / (1.0 + l0))
    if plant.delay:
        times, model = _delayed_times(plant, controller, loop, m, (num, char_t, poles), notes)
    else:
        times = step_metrics(_step_response(_pad_to(num, char_t.size), char_t, poles))
        if times["settling_time"] is None:
            notes.append("the closed loop has zero DC gain: the output does not follow a step")
    return Performance(True, **_margin_fields(m), **times, steadystate_error=float(sse),
                       closed_loop_poles=cl_poles, time_model=model, notes=tuple(notes))


def _fastest(plant: Plant, controller: Controller, m: dict[str, Any]) -> float:
    """The highest frequency the delayed loop's signals carry: block poles and crossovers."""
    roots = [abs(r) for p in (plant.den, controller.den) if len(p) > 1 for r in np.roots(np.asarray(p, float))]
    freqs = [*m["gain_crossovers"], m["phase_crossover"] or 0.0]
    return max([1e-300, *roots, *freqs])


def _delayed_times(plant: Plant, controller: Controller, loop: Loop, m: dict[str, Any],
                   pade_model: tuple[np.ndarray, np.ndarray, np.ndarray],
                   notes: list[str]) -> tuple[dict[str, float | None], str]:
    """Time figures of a stable delayed loop from the exact delay (method of steps).

    The horizon starts from the Padé model's modal bound and doubles until the last
    quarter of the run stays within half the band. A loop that would need more than
    ``MAX_BLOCKS`` delay intervals gets no time figures, and a note, rather than Padé ones.
    """
    from controlagent import delayed

    none: dict[str, float | None] = {"settling_time": None, "overshoot": None, "rise_time": None}
    l0 = _dc_loop_gain(loop)
    final = 1.0 if math.isinf(l0) else l0 / (1.0 + l0)
    if final == 0 or not math.isfinite(final):
        notes.append("the closed loop has zero DC gain: the output does not follow a step")
        return none, "exact"
    tau = plant.delay
    _, steps = delayed.step_size(tau, _fastest(plant, controller, m))
    t_end = _pade_horizon(pade_model, SETTLING_BAND * abs(final)) or 20 * tau
    t_end += 4 * tau
    while True:
        blocks = int(math.ceil(t_end / tau)) + 1
        if blocks > delayed.MAX_BLOCKS or blocks * (steps + 1) > delayed.MAX_SAMPLES:
            notes.append(f"the exact delayed step response would need more than {delayed.MAX_BLOCKS} delay "
                         "intervals (the loop settles far slower than its delay); no time figures")
            return none, "exact"
        t, y = delayed.simulate(np.asarray(plant.num, float), np.asarray(plant.den, float),
                                np.asarray(controller.num, float), np.asarray(controller.den, float),
                                tau, blocks, steps)
        if np.all(np.isfinite(y)) and delayed.settled(t, y, final, SETTLING_BAND):
            return delayed.sampled_metrics(t, y, final, SETTLING_BAND), "exact"
        t_end *= 2


def _pade_horizon(pade_model: tuple[np.ndarray, np.ndarray, np.ndarray], band_amp: float) -> float | None:
    """The modal settling horizon of the Padé model, a first guess for the exact one."""
    num, char, poles = pade_model
    if np.any(poles.real >= 0):
        return None
    horizon = _step_response(_pad_to(num, char.size), char, poles).horizon(band_amp)
    return horizon if math.isfinite(horizon) and horizon > 0 else None


def _pad_to(p: np.ndarray, size: int) -> np.ndarray:
    return lpad(trim(p), size)


def step_response(plant: Plant, controller: Controller, pade_order: int = 5) -> StepResponse | None:
    """Closed-loop unit step response in modal form, or None when the loop is unstable."""
    num, char, _ = closed_loop(plant, controller, pade_order)
    char = trim(char)
    if char.size < 2 or char.size < trim(num).size:
        return None
    poles = np.roots(char)
    if np.any(poles.real >= 0):
        return None
    return _step_response(_pad_to(num, char.size), char, poles)


def _margin_fields(m: dict[str, Any]) -> dict[str, Any]:
    return {k: m[k] for k in ("phase_margin", "gain_margin", "gain_crossover", "phase_crossover",
                              "gain_margin_lower", "gain_crossovers", "phase_margins", "phase_crossovers")}


def _dc_loop_gain(loop: Loop) -> float:
    """L(0) (real), or inf when L has a pole at the origin."""
    d0, n0 = loop.den[-1], loop.num[-1]
    if d0 == 0:
        k = len(loop.den) - 1 - np.flatnonzero(loop.den)[-1]
        kn = len(loop.num) - 1 - np.flatnonzero(loop.num)[-1]
        return _INF if k > kn else (0.0 if kn > k else float(loop.num[len(loop.num) - 1 - kn] / loop.den[len(loop.den) - 1 - k]))
    return float(n0 / d0)


def simulate_delayed_step(
    plant: Plant, controller: Controller, t_end: float, steps_per_delay: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Exact-delay closed-loop step response by the method of steps (ZOH, dt = delay/m).

    The plant input is the controller output delayed by exactly ``plant.delay``; both
    blocks are discretised exactly (matrix exponential), so the only error is the hold
    of the controller output over dt. Used to measure how far the Padé model is off.
    """
    from scipy.signal import cont2discrete, tf2ss

    if plant.delay <= 0:
        raise ValueError("simulate_delayed_step needs a plant with a delay")
    dt = plant.delay / steps_per_delay
    ag, bg, cg, dg, _ = cont2discrete(tf2ss(plant.num, plant.den), dt)
    ak, bk, ck, dk, _ = cont2discrete(tf2ss(controller.num, controller.den), dt)
    n = int(math.ceil(t_end / dt)) + 1
    xg, xk = np.zeros(ag.shape[0]), np.zeros(ak.shape[0])
    u_hist = np.zeros(n + steps_per_delay)
    y = np.empty(n)
    for i in range(n):
        u_del = u_hist[i]
        y[i] = (cg @ xg)[0] + dg[0, 0] * u_del
        e = 1.0 - y[i]
        u = (ck @ xk)[0] + dk[0, 0] * e
        u_hist[i + steps_per_delay] = u
        xg = ag @ xg + bg[:, 0] * u_del
        xk = ak @ xk + bk[:, 0] * e
    return np.arange(n) * dt, y


def settling_time_of(t: np.ndarray, y: np.ndarray, final: float, band: float = SETTLING_BAND) -> float:
    """Last time a sampled response is outside ``final ± band*|final|`` (linear interpolation)."""
    err = np.abs(y - final) - band * abs(final)
    out = np.flatnonzero(err > 0)
    if out.size == 0:
        return float(t[0])
    k = out[-1]
    if k + 1 >= len(t):
        return _INF
    return float(t[k] + err[k] * (t[k + 1] - t[k]) / (err[k] - err[k + 1]))
