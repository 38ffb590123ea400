"""The expert's last resort: a search of the whole controller family, with the evaluator as judge.

When the expert's bandwidth search has stalled (:func:`controlagent.agents.expert.propose`
calls this only then), an engineer stops reasoning from one Bode reading at a time and
measures many designs: classic tuning rules first, then a local search around the best.

* **Seeds.** SIMC's settings (:mod:`controlagent.agents.classic`) at every detuning step of
  ``tau_c``, for both structures (PI and PID), written in the family's knobs; then the
  phase geometry's sizing (:func:`controlagent.agents.phase_geometry.shape_at`) for both
  splits of the phase at crossovers across the band where the margin can be supplied.
* **Search.** A pattern search from the best seeds over ``log omega_L``, ``log beta_b``
  and ``log beta_l`` (each alone, and ``omega_L`` moved with a zero kept in place),
  shrinking its steps when no neighbour is better.
* **Judge.** Every candidate is measured by :func:`controlagent.control.evaluator.measure`
  and assessed against the requirements, with the knobs rounded as the expert answers
  them, so a design found here meets the requirements when the loop measures it.

The expert's earlier designs join the seeds. Where no design is found, :class:`Found`
carries the closest trade-off: the design that keeps the phase margin with the settling
time nearest the window. The result depends on the plant, the agent, the requirements and
the set of earlier designs only, so it is computed once for each.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from controlagent.agents import classic
from controlagent.agents.phase_geometry import BETA_B_MAX, BETA_L_MAX, OMEGA_MAX, PM_PAD, Facts, feasible_range, \
    shape_at, shape_knobs
from controlagent.control.evaluator import Performance, measure
from controlagent.control.loopshape import loop_shaping
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements, assess
from controlagent.errors import ControlAgentError

#: Designs the search may measure in one run (a measurement takes a few milliseconds).
MAX_TRIES = 300
#: Seeds the pattern search starts from, best first.
STARTS = 3
#: The pattern search's first steps (factors on omega_L, beta_b, beta_l) and its finest.
FIRST_STEP = (1.5, 2.0, 2.0)
FINEST_STEP = 1.02
#: The lowest PI-zero knob the search moves in log terms (0 itself is pure integral action).
BETA_B_FLOOR = 0.01
#: Crossovers of the phase-geometry seeds per split.
GRID_SEEDS = 9


@dataclass(frozen=True)
class Trial:
    """One measured candidate: the knobs as answered and what the evaluator measured."""

    knobs: tuple[float, ...]
    performance: Performance | None
    success: bool
    miss: float  # 0 for a success; how far the design is from the requirements otherwise
    origin: str  # where the candidate came from, for the design text


@dataclass(frozen=True)
class Found:
    """What the search measured: a design meeting every requirement, or the closest trade-off."""

    best: Trial | None  # a success when there is one, else the smallest miss
    closest: Trial | None  # the design keeping the phase margin whose Ts is nearest the window
    tried: int
    classic: bool = True  # whether SIMC's rules gave seeds (not outside them: unstable poles, LHP zeros)

    @property
    def success(self) -> bool:
        return self.best is not None and self.best.success


def rounded(knobs: tuple[float, ...] | list[float]) -> tuple[float, ...]:
    """Knobs inside their bounds and rounded to 4 significant digits, as the expert answers them."""
    out = [min(max(float(knobs[0]), 1e-12), OMEGA_MAX), min(max(float(knobs[1]), 0.0), BETA_B_MAX)]
    if len(knobs) > 2:
        out.append(min(max(float(knobs[2]), 1.0), BETA_L_MAX))
    return tuple(float(f"{x:.4g}") for x in out)


def _measure(plant: Plant, knobs: tuple[float, ...]) -> Performance | None:
    """The evaluator's reading of a design, None when no controller or measurement results."""
    try:
        return measure(plant, loop_shaping(plant, *knobs))
    except (ControlAgentError, ValueError, TypeError, ArithmeticError):
        return None


def miss(perf: Performance | None, req: Requirements) -> float:
    """How far a measured design is from the requirements: 0 when met, infinite when unstable.

    A short margin counts per 10 deg, a settling time outside the window by its log ratio
    to the nearer edge, and the optional limits (steady-state error, gain margin,
    overshoot) by comparable shares; the pattern search goes down this number.
    """
    if perf is None or not perf.stable or perf.settling_time is None or not math.isfinite(perf.settling_time):
        return math.inf
    out = max(req.phase_margin_min - perf.phase_margin, 0.0) / 10.0 + window_gap(perf, req)
    sse = req.steadystate_error_max
    if sse is not None and perf.steadystate_error is not None and perf.steadystate_error > sse:
        out += 1.0 + math.log10(perf.steadystate_error / max(sse, 1e-300))
    if req.gain_margin_min is not None and perf.gain_margin < req.gain_margin_min:
        out += (req.gain_margin_min - perf.gain_margin) / 6.0
    omax = req.overshoot_max
    if omax is not None and perf.overshoot is not None and perf.overshoot > omax:
        out += (perf.overshoot - omax) / 10.0
    return out


def window_gap(perf: Performance, req: Requirements) -> float:
    """Log distance of the settling time from the window (0 inside it)."""
    ts = perf.settling_time or math.inf
    if ts > req.settling_time_max:
        return math.log(ts / req.settling_time_max)
    return math.log(req.settling_time_min / ts) if ts < req.settling_time_min else 0.0


def _classic_seeds(f: Facts) -> list[tuple[tuple[float, ...], str]]:
    """SIMC's designs at every detuning step, both structures, in the family's knobs (none outside its rules)."""
    try:
        models = classic.candidates(f.plant)
    except ControlAgentError:
        return []
    out = []
    for mult in classic.DETUNE:
        for model in models:
            tuning = classic.rules(model, mult * classic.base_tau_c(model))
            try:
                knobs = classic.knobs(f.plant, tuning, f.lead)
            except (ControlAgentError, ValueError, ArithmeticError):
                continue
            out.append((rounded(knobs), f"SIMC {tuning.kind} with tau_c = {mult:g} x theta"))
    return out


def _geometry_seeds(f: Facts) -> list[tuple[tuple[float, ...], str]]:
    """The phase geometry's sizing across the band of feasible crossovers, for both splits of the phase."""
    out = []
    goal = f.req.phase_margin_min + PM_PAD
    for lead_first in ((False, True) if f.lead else (False,)):
        rng = feasible_range(f, goal, lead_first)
        lo, hi = rng.lo / 3.0, max(rng.hi, rng.lo)
        for w in np.geomspace(lo, hi, GRID_SEEDS):
            shape = shape_at(f, float(w), rng.pm_goal, lead_first)
            out.append((rounded(shape_knobs(shape, float(w))), "the phase geometry"))
    return out


class _Judge:
    """Measures candidates once each, keeps them in order, and stops at the first success."""

    def __init__(self, f: Facts) -> None:
        self.f = f
        self.trials: dict[tuple[float, ...], Trial] = {}
        self.hit: Trial | None = None

    @property
    def spent(self) -> bool:
        return self.hit is not None or len(self.trials) >= MAX_TRIES

    def __call__(self, knobs: tuple[float, ...], origin: str) -> Trial:
        knobs = rounded(knobs)
        if knobs in self.trials:
            return self.trials[knobs]
        perf = _measure(self.f.plant, knobs)
        ok = perf is not None and assess(perf, self.f.req).success
        trial = Trial(knobs, perf, ok, 0.0 if ok else miss(perf, self.f.req), origin)
        self.trials[knobs] = trial
        if ok and self.hit is None:
            self.hit = trial
        return trial


def _directions(n: int) -> list[tuple[float, ...]]:
    """Unit moves of each knob, then omega_L moved with the integral zero (and the lead zero) kept in place."""
    units = [tuple(float(i == d) for i in range(n)) for d in range(n)]
    together = [(1.0, 1.0) + (0.0,) * (n - 2)]
    if n == 3:
        together += [(1.0, 0.0, 1.0), (1.0, 1.0, 1.0)]
    return units + together


def _to_log(knobs: tuple[float, ...]) -> list[float]:
    return [math.log(knobs[0]), math.log(max(knobs[1], BETA_B_FLOOR)), *(math.log(k) for k in knobs[2:])]


def _from_log(x: list[float]) -> tuple[float, ...]:
    return rounded([math.exp(v) for v in x])


def _pattern(judge: _Judge, start: Trial) -> None:
    """Walk downhill in ``miss`` from ``start`` (log knobs), halving the steps when stuck."""
    x, here = _to_log(start.knobs), start
    steps = [math.log(s) for s in FIRST_STEP[:len(x)]]
    dirs = _directions(len(x))
    while not judge.spent and max(steps) > math.log(FINEST_STEP):
        moved = False
        for d in dirs:
            for sign in (1.0, -1.0):
                cand = [v + sign * s * di for v, s, di in zip(x, steps, d)]
                trial = judge(_from_log(cand), "a search around the best seeds")
                if trial.miss < here.miss:
                    x, here, moved = cand, trial, True
                    break
                if judge.spent:
                    return
            if moved:
                break
        if not moved:
            steps = [s / 2.0 for s in steps]


def _closest(trials: list[Trial], req: Requirements) -> Trial | None:
    """The design keeping the phase margin (and stable, settling) whose settling time is nearest the window."""
    ok = [t for t in trials if t.performance is not None and math.isfinite(t.miss)
          and t.performance.phase_margin >= req.phase_margin_min]
    return min(ok, key=lambda t: (window_gap(t.performance, req), t.miss)) if ok else None  # type: ignore[arg-type]


def run_search(f: Facts, earlier: tuple[tuple[float, ...], ...] = ()) -> Found:
    """Seeds from SIMC, the phase geometry and the ``earlier`` designs, then a pattern search; the first success ends it."""
    judge = _Judge(f)
    simc = _classic_seeds(f)
    seeds = simc + _geometry_seeds(f) + [(k, "an earlier design") for k in earlier]
    for knobs, origin in seeds:
        judge(knobs, origin)
        if judge.spent:
            break
    started: list[Trial] = []
    while not judge.spent and len(started) < STARTS:
        fresh = [t for t in judge.trials.values() if math.isfinite(t.miss) and t not in started]
        if not fresh:
            break
        start = min(fresh, key=lambda t: t.miss)
        started.append(start)
        _pattern(judge, start)
    trials = list(judge.trials.values())
    finite = [t for t in trials if math.isfinite(t.miss)]
    best = judge.hit or (min(finite, key=lambda t: t.miss) if finite else None)
    return Found(best, judge.hit or _closest(trials, f.req), len(trials), bool(simc))


#: Searches kept, by task (the oldest is dropped first).
MEMO_SIZE = 64
_MEMO: dict[str, Found] = {}


def search(f: Facts, earlier: Sequence[Sequence[float]] = ()) -> Found:
    """:func:`run_search` for this task and these earlier designs, computed once for each."""
    seen = tuple(sorted({rounded(list(k)) for k in earlier if len(k) == (3 if f.lead else 2)}))
    key = json.dumps([f.agent, f.plant.to_dict(), f.req.to_dict(), seen], sort_keys=True, default=str)
    if key not in _MEMO:
        if len(_MEMO) >= MEMO_SIZE:
            _MEMO.pop(next(iter(_MEMO)))
        _MEMO[key] = run_search(f, seen)
    return _MEMO[key]


def measured(f: Facts, knobs: list[float] | tuple[float, ...], origin: str = "the bandwidth search") -> Trial:
    """One design measured and assessed as the loop will (the knobs rounded as answered)."""
    return _Judge(f)(tuple(knobs), origin)
