"""The rule-based expert engineer: loop-shaping knobs from plant, requirements and history.

It tunes the controller family of ``docs/controller.md`` the way a control engineer does with a Bode
plot and a step response at hand, with no LLM:

* **Phase first.** At a candidate crossover ``omega_L`` the plant's phase is read off
  its frequency response; the PI zero (``beta_b``) and, for agents 3, 4 and 6, the lead
  (``beta_l``) are sized so that the phase margin lands a few degrees above the minimum
  (the PI lags by ``90 - atan(beta_b)`` deg, the lead adds ``2 atan(beta_l) - 90`` deg).
  For a first-order plant the PI zero is put on the plant pole instead, which leaves
  ``L = omega_L/s`` (plus the delay for agent 5): 90 deg of phase, less ``omega_L tau``.
* **Bandwidth second.** ``omega_L`` starts from the settling-time target (about
  ``ln 50 / Ts`` for a first-order-like loop, more for loops that overshoot), is kept
  where the phase can be supplied (well above an unstable pole, below a delay's reach,
  off a lightly damped resonance) and is then corrected from the measured settling
  times: a log-log secant while all readings are on one side of the window, and an
  interpolation inside the bracket once readings on both sides exist.
* **Margins that fall short** (several crossovers, a resonance) raise the phase aimed for.
* **A second split** for the lead agents: when eight readings have not met the window
  and a higher crossover came out slower than a lower one (the low PI zero's tail or the
  ringing grows with the bandwidth), the search starts again with the PI zero on the
  crossover (``beta_b = 1``) and the lead supplying the rest.
* **Never the wrong way.** Without a lead, a loop measured too slow only moves up and one
  too fast only down, unless two readings showed Ts rising with ``omega_L``; past the
  padded range the pad is traded for bandwidth, and when nothing new is left that way the
  fastest design is kept and the text says the window is out of reach.

:func:`propose` is a pure function of its inputs; the ``design`` text explains each step
with the measured numbers, so its traces can teach a small model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np

from controlagent.analysis import Performance
from controlagent.loopshape import LEAD_AGENTS
from controlagent.memory import Attempt
from controlagent.plant import Plant
from controlagent.requirements import Requirements

__all__ = ["Attempt", "Candidate", "Proposal", "candidates", "propose"]
OMEGA_MAX = 1e4
BETA_B_MAX = 100.0
BETA_L_MAX = 100.0
BETA_B_START = math.sqrt(10.0)
LN50 = math.log(50.0)  # 2% settling of a first-order lag, in time constants
PM_PAD = 3.0  # deg aimed above the required phase margin
LEAD_EASY = 15.0  # lead ratio used before the PI zero is moved down
BETA_B_EASY = 30.0  # PI shape used before the lead grows past LEAD_EASY
CANCEL_OVER = 1.02  # PI zero a little below the plant pole: PM just above 90 deg
MAX_DESIGN_CHARS = 400


@dataclass(frozen=True)
class Proposal:
    """One answer of the expert: reasoning text and the knobs for Python to realise."""

    design: str
    parameter: list[float]


# --------------------------------------------------------------------------- plant facts

@dataclass(frozen=True)
class _Facts:
    """What the engineer notes about the task before touching a knob."""

    agent: int
    plant: Plant
    req: Requirements
    lead: bool
    ts_lo: float
    ts_hi: float
    ts_goal: float
    w_unstable: float  # largest |p| over closed right-half-plane poles, 0 if none
    zones: tuple[tuple[float, float], ...]  # crossover bands to avoid (lightly damped pairs)
    w_scale: float  # a characteristic plant frequency


def _facts(agent: int, plant: Plant, req: Requirements) -> _Facts:
    lo, hi = req.settling_time_min, req.settling_time_max
    poles = plant.poles
    rhp = [abs(p) for p in poles if p.real >= 0]
    zones = [z for z in (_resonance_zone(plant, p) for p in poles) if z is not None]
    mags = [abs(p) for p in poles if abs(p) > 0]
    if plant.delay:
        mags.append(1.0 / plant.delay)
    w_scale = math.exp(sum(math.log(m) for m in mags) / len(mags)) if mags else 1.0
    return _Facts(agent, plant, req, agent in LEAD_AGENTS, lo, hi, ts_goal(lo, hi),
                  max(rhp, default=0.0), tuple(sorted(zones)), w_scale)


def _resonance_zone(plant: Plant, pole: complex) -> tuple[float, float] | None:
    """Crossovers to avoid around a lightly damped stable pair (``zeta < 0.7``).

    Below the band an integral-only loop keeps the resonance peak under 0.4 (about 8 dB
    of gain margin): ``omega_L <= 0.4 wn |G(0)| / |G(j wn)|``, which is ``0.8 zeta wn``
    for a bare second-order plant. Above ``1.8 wn`` the lead can damp the pair.
    """
    if not (pole.imag > 0 and pole.real < 0):
        return None
    wn = abs(pole)
    zeta = -pole.real / wn
    if zeta >= 0.7:
        return None
    low = 0.8 * zeta * wn
    if plant.den[-1] != 0:
        peak = abs(_response(plant, wn)) / abs(_response(plant, 1e-6 * wn))
        low = 0.4 * wn / max(peak, 1.0)
    return low, 1.8 * wn


def ts_goal(lo: float, hi: float) -> float:
    """Settling time to aim at: a little inside the middle of the window, on the fast side.

    Misses tend to come out slow (a PI tail, a ringing mode), so the aim leans fast.
    """
    return lo + 0.45 * (hi - lo)


def _response(plant: Plant, w: float) -> complex:
    with np.errstate(all="ignore"):
        return complex(plant.response(w))


def plant_phase_margin(plant: Plant, w: float) -> float:
    """``180 + arg G(jw)`` in deg, wrapped into [-180, 180): the plant's share of the PM.

    On a pole or zero of the imaginary axis the phase is undefined; it then reads as the
    worst case, -180.
    """
    g = _response(plant, w)
    if not (math.isfinite(g.real) and math.isfinite(g.imag)) or g == 0:
        return -180.0
    return (math.degrees(math.atan2(g.imag, g.real)) + 180.0 + 180.0) % 360.0 - 180.0


def _off_axis(plant: Plant, w: float) -> float:
    """Step a crossover off an imaginary-axis pole or zero, where no gain can be computed."""
    for _ in range(8):
        g = abs(_response(plant, w))
        if math.isfinite(g) and g > 0:
            return w
        w *= 1.01
    return w


def pi_phase(beta_b: float) -> float:
    """Phase (deg) of the integral boost at omega_L: ``atan(beta_b) - 90``."""
    return math.degrees(math.atan(beta_b)) - 90.0


def lead_phase(beta_l: float) -> float:
    """Phase (deg) of the lead at omega_L: ``2 atan(beta_l) - 90``."""
    return 2.0 * math.degrees(math.atan(beta_l)) - 90.0


def _tan_deg(x: float) -> float:
    return math.tan(math.radians(x))


# --------------------------------------------------------------------------- shapes

CANCEL = "PI zero on the plant pole"


@dataclass(frozen=True)
class _Shape:
    """Knobs for one crossover, with the phase margin they are expected to give.

    ``effort`` grades how hard the structure is pushed: 0 PI alone (or the pole-cancelling
    PI), 1 a moderate lead and PI zero (``beta_l <= 15``, ``beta_b <= 10``), 2-4 ever
    stronger lead and lower PI zeros, 5 not enough phase even at the bounds.
    """

    beta_b: float
    beta_l: float | None
    pm_expected: float
    effort: int
    how: str  # short phrase for the design text

    @property
    def feasible(self) -> bool:
        return self.effort < 5


def _pole_of_first_order(plant: Plant) -> float:
    return float(plant.den[1] / plant.den[0])


def shape_at(f: _Facts, w: float, pm_goal: float, lead_first: bool = False) -> _Shape:
    """Size beta_b (and beta_l) for crossover ``w`` so the phase margin reaches ``pm_goal``.

    A stable first-order plant under agents 1 and 5 gets its pole cancelled by the PI
    zero. Otherwise the controller must supply ``psi = pm_goal - (180 + arg G)`` deg at
    ``w``: the PI alone when that is a lag; else the lead first (up to ``beta_l = 15``),
    then a lower PI zero (``beta_b`` up to 30), then more lead, then the PI zero as low as
    the bounds allow. Around an unstable pole a controller zero (``w/beta_b``,
    ``w/beta_l``) below the pole leaves a slow closed-loop pole next to it, so such a
    shape counts as hard even when the phase works out. ``lead_first`` sizes the second
    split instead (:func:`_lead_first_shape`).
    """
    shape = _lead_first_shape(f, w, pm_goal) if lead_first and f.lead else _phase_shape(f, w, pm_goal)
    if f.w_unstable > 0 and shape.feasible:
        zeros = [w / shape.beta_b] if shape.beta_b > 0 else []
        if shape.beta_l is not None and shape.beta_l > 1.0:
            zeros.append(w / shape.beta_l)
        slowest = min(zeros, default=math.inf)
        effort = 2 if slowest < 0.5 * f.w_unstable else (1 if slowest < f.w_unstable else 0)
        if effort > shape.effort:
            return replace(shape, effort=effort)
    return shape


LEAD_FIRST_BB = 1.0  # the second split: PI zero on the crossover (-45 deg), the lead does the rest
LEAD_FIRST = "PI zero on the crossover, the lead for the rest"


def _lead_first_shape(f: _Facts, w: float, pm_goal: float) -> _Shape:
    """The second split of the phase, for when the first one cannot settle in time.

    The PI zero sits on the crossover (``beta_b = 1``, -45 deg), so no slow PI tail is
    left below it, and the lead supplies the rest; once the lead is at its bound the PI
    zero moves down again. With an integrator in the plant the strong lead's zero far
    below the crossover leaves the loop PD-like, which settles where the first split rings.
    """
    mg = plant_phase_margin(f.plant, w)
    psi = pm_goal - mg
    lead = psi - pi_phase(LEAD_FIRST_BB)
    if lead <= 0.0:
        return _Shape(_tan_deg(90.0 + psi) if psi > -90.0 else 0.0, 1.0, pm_goal, 1,
                      "integral action, no lead needed")
    if lead <= lead_phase(BETA_L_MAX):
        return _Shape(LEAD_FIRST_BB, _tan_deg((90.0 + lead) / 2.0), pm_goal, 2, LEAD_FIRST)
    lag = psi - lead_phase(BETA_L_MAX)
    if lag <= pi_phase(BETA_B_MAX):
        return _Shape(_tan_deg(90.0 + lag), BETA_L_MAX, pm_goal, 3, "all the lead, PI zero just below")
    pm = mg + pi_phase(BETA_B_MAX) + lead_phase(BETA_L_MAX)
    return _Shape(BETA_B_MAX, BETA_L_MAX, pm, 5, "all the phase the structure has")


def _phase_shape(f: _Facts, w: float, pm_goal: float) -> _Shape:
    """The phase-only sizing behind :func:`shape_at`."""
    mg = plant_phase_margin(f.plant, w)
    if f.agent in (1, 5) and f.plant.order == 1:
        b = _pole_of_first_order(f.plant)
        if b > 0 and CANCEL_OVER * w / b <= BETA_B_MAX:
            bb = CANCEL_OVER * w / b
            pm = mg + pi_phase(bb)
            return _Shape(bb, None, pm, 0 if pm >= min(pm_goal, 90.0) else 5, CANCEL)
    psi = pm_goal - mg
    bl_none = 1.0 if f.lead else None
    if psi <= -90.0:
        return _Shape(0.0, bl_none, mg - 90.0, 0, "pure integral action")
    if not f.lead:
        if psi <= pi_phase(BETA_B_MAX):
            bb = _tan_deg(90.0 + psi)
            return _Shape(bb, None, pm_goal, 0 if bb <= 10.0 else 1, "PI zero sized for the phase")
        return _Shape(BETA_B_MAX, None, mg + pi_phase(BETA_B_MAX), 5, "PI zero as low as it goes")
    if psi <= pi_phase(BETA_B_START):
        return _Shape(_tan_deg(90.0 + psi), 1.0, pm_goal, 0, "integral action, no lead needed")
    lead = psi - pi_phase(BETA_B_START)
    if lead <= lead_phase(LEAD_EASY):
        return _Shape(BETA_B_START, _tan_deg((90.0 + lead) / 2.0), pm_goal, 1, "lead for the missing phase")
    lag = psi - lead_phase(LEAD_EASY)
    if lag <= pi_phase(BETA_B_EASY):
        bb = _tan_deg(90.0 + lag)
        return _Shape(bb, LEAD_EASY, pm_goal, 1 if bb <= 10.0 else 2, "lead plus a lower PI zero")
    lead = psi - pi_phase(BETA_B_EASY)
    if lead <= lead_phase(BETA_L_MAX):
        return _Shape(BETA_B_EASY, _tan_deg((90.0 + lead) / 2.0), pm_goal, 3, "strong lead, low PI zero")
    lag = psi - lead_phase(BETA_L_MAX)
    if lag <= pi_phase(BETA_B_MAX):
        return _Shape(_tan_deg(90.0 + lag), BETA_L_MAX, pm_goal, 4, "all the lead, PI zero very low")
    pm = mg + pi_phase(BETA_B_MAX) + lead_phase(BETA_L_MAX)
    return _Shape(BETA_B_MAX, BETA_L_MAX, pm, 5, "all the phase the structure has")


def _grid(f: _Facts) -> np.ndarray:
    """Candidate crossovers: above the fastest unstable pole, else from far below the plant."""
    if f.w_unstable > 0:
        start = f.w_unstable * (1.2 if f.lead else 1.0)
        return np.geomspace(start, max(OMEGA_MAX, start), 300)
    return np.geomspace(1e-5 * f.w_scale, OMEGA_MAX, 300)


def _first_band(grid: np.ndarray, ok: list[bool], min_ratio: float = 2.0) -> tuple[float, float] | None:
    """(first, last) frequency of the first stretch of True spanning at least ``min_ratio``.

    Near a lightly damped or unstable pair the phase swings, and a sliver there can look
    usable on phase alone; a band a Bode plot would recommend is wider than that. Falls
    back to the widest stretch when none is that wide.
    """
    runs: list[tuple[int, int]] = []
    start = None
    for i, v in enumerate(ok + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            runs.append((start, i - 1))
            start = None
    if not runs:
        return None
    wide = [r for r in runs if grid[r[1]] >= min_ratio * grid[r[0]]]
    a, b = wide[0] if wide else max(runs, key=lambda r: grid[r[1]] / grid[r[0]])
    return float(grid[a]), float(grid[b])


@dataclass(frozen=True)
class _Range:
    """Crossovers where the phase aimed at can be supplied (read off the plant's Bode phase)."""

    lo: float
    hi: float
    easy_lo: float  # lowest crossover needing at most a moderate lead
    pm_goal: float  # the phase margin aimed at (relaxed when the first goal is out of reach)
    reachable: bool


def feasible_range(f: _Facts, pm_goal: float, lead_first: bool = False) -> _Range:
    """The first wide band of crossovers where :func:`shape_at` reaches the goal.

    When ``pm_goal`` is out of reach everywhere the goal is relaxed toward the bare
    minimum; when even that fails the crossover with the most phase is returned.
    """
    grid = _grid(f)
    pmin = f.req.phase_margin_min
    for goal in (pm_goal, pmin + 1.0, pmin + 0.2):
        if goal > pm_goal:
            continue
        shapes = [shape_at(f, float(w), goal, lead_first) for w in grid]
        run = _first_band(grid, [s.feasible for s in shapes])
        if run is not None:
            easy = _first_band(grid, [s.effort <= (2 if lead_first else 1) for s in shapes])
            return _Range(run[0], run[1], easy[0] if easy else run[0], goal, True)
    best = float(max(grid, key=lambda w: shape_at(f, float(w), pm_goal, lead_first).pm_expected))
    return _Range(best, best, best, pm_goal, False)


# --------------------------------------------------------------------------- history

@dataclass(frozen=True)
class _Point:
    """One measured design, reduced to what the bandwidth search needs."""

    w: float
    ts: float | None  # None: unstable or no settling time
    direction: int  # +1: omega_L must rise, -1: must fall, 0: no move needed for Ts


def _read(f: _Facts, a: Any) -> _Point | None:
    perf = getattr(a, "performance", None)
    par = list(getattr(a, "parameter", []) or [])
    if perf is None or not par:
        return None
    w = float(par[0])
    if not (math.isfinite(w) and w > 0):
        return None
    ts = perf.settling_time if perf.stable else None
    if ts is None or not math.isfinite(ts):
        return _Point(w, None, 1 if f.w_unstable > 0 and not f.plant.delay else -1)
    direction = 1 if ts > f.ts_hi else (-1 if ts < f.ts_lo else 0)
    if direction == 0 and _gm_short(f, perf) > 0 and f.w_unstable == 0:
        direction = -1
    return _Point(w, ts, direction)


def _gm_short(f: _Facts, perf: Performance) -> float:
    """dB missing from the gain margin (0 when not required or met)."""
    gmin = f.req.gain_margin_min
    return 0.0 if gmin is None or perf.gain_margin >= gmin else gmin - perf.gain_margin


def _pm_pad(f: _Facts, history: Sequence[Any]) -> float:
    """Degrees aimed above PM_min: the base pad plus every shortfall seen so far.

    A phase margin that came out short (several crossovers, a resonance), too much
    overshoot, or (for an unstable plant) a short gain margin each raise the pad.
    """
    pad = PM_PAD
    for a in history:
        perf = getattr(a, "performance", None)
        if perf is None or not perf.stable:
            continue
        if perf.phase_margin < f.req.phase_margin_min:
            pad += min(f.req.phase_margin_min - perf.phase_margin, 30.0) + 2.0
        omax = f.req.overshoot_max
        if omax is not None and perf.overshoot is not None and perf.overshoot > omax:
            pad += 5.0
        if f.w_unstable > 0 and _gm_short(f, perf) > 0:
            pad += 3.0
    return min(pad, 179.0 - f.req.phase_margin_min)


# --------------------------------------------------------------------------- bandwidth

#: Rule-of-thumb ``Ts * omega_L`` per loop kind (rad): a first-order-like loop settles in
#: ln 50 time constants; loops that overshoot or carry a slow PI tail take longer.
TS_INTEGRAL = 3.7
TS_LEAD = 8.0
TS_LEAD_RESONANT = 15.0
TS_UNSTABLE_LEAD = 11.0


def _ts_unstable_pi(pm_goal: float) -> float:
    """``Ts * omega_L`` of a PI loop around an unstable pole: more PM needs a lower PI zero."""
    return 8.0 + 12.0 * max(pm_goal - 45.0, 0.0) / 45.0


def _first_omegas(f: _Facts, rng: _Range) -> list[tuple[float, str]]:
    """Initial crossovers from the settling-time goal, each with its rule; the first is the pick.

    The alternatives after the pick are the other rules of thumb an engineer would weigh.
    """
    ts = f.ts_goal
    rules: list[tuple[float, str]] = []
    if f.agent == 1 and f.plant.order == 1:
        rules.append((LN50 / ts, "Ts ~ 3.9/omega_L"))
    if f.agent == 5 and f.plant.order == 1 and f.plant.delay:
        rules.append((LN50 / max(ts - f.plant.delay, 0.5 * ts), "Ts ~ 3.9/omega_L + tau"))
    if f.w_unstable > 0:
        c = TS_UNSTABLE_LEAD if f.lead else _ts_unstable_pi(rng.pm_goal)
        rules.append((max(c / ts, rng.easy_lo), f"Ts ~ {c:.0f}/omega_L for a loop around an unstable pole"))
    w_int = TS_INTEGRAL / ts
    integral = (w_int, "Ts ~ 3.7/omega_L with integral action on a much faster plant")
    above = [b for a, b in f.zones if a < w_int]
    resonance = [(max(TS_LEAD_RESONANT / ts, max(above)), "crossing above the resonance, Ts ~ 15/omega_L")] if above else []
    lead = (TS_LEAD / ts, "Ts ~ 8/omega_L with lead")
    if shape_at(f, w_int, rng.pm_goal).effort == 0 and not any(a < w_int < b for a, b in f.zones):
        rules += [integral, *resonance, lead]
    else:
        rules += [*resonance, lead, integral]
    return rules


def _secant(p: _Point, q: _Point | None, target: float) -> float:
    """Log-log step from point p toward Ts = target, slope from q (default Ts ~ 1/omega)."""
    slope = -1.0
    if q is not None and q.ts and p.ts and q.w != p.w:
        s = math.log(q.ts / p.ts) / math.log(q.w / p.w)
        if s < 0:
            slope = min(max(s, -2.0), -0.5)
    return p.w * math.exp(math.log(target / (p.ts or target)) / slope)


def _nearest(ref: _Point, pts: list[_Point]) -> _Point | None:
    others = [p for p in pts if p is not ref and p.ts and p.w != ref.w]
    return min(others, key=lambda p: abs(math.log(p.w / ref.w))) if others else None


def _move_up(f: _Facts, pts: list[_Point]) -> tuple[float, str]:
    ref = max((p for p in pts if p.direction > 0), key=lambda p: p.w)
    if ref.ts is None:
        return ref.w * 2.0, "doubling it to get the loop gain above the unstable pole"
    w = _secant(ref, _nearest(ref, pts), f.ts_goal)
    return min(max(w, ref.w * 1.15), ref.w * 8.0), "scaling by the measured Ts ratio"


def _move_down(f: _Facts, pts: list[_Point]) -> tuple[float, str]:
    ref = min((p for p in pts if p.direction < 0), key=lambda p: p.w)
    if ref.ts is None:
        return ref.w * 0.5, "halving it to get back to a stable loop"
    if ref.ts >= f.ts_lo:
        return ref.w / 1.4, "backing off to buy gain margin"
    w = _secant(ref, _nearest(ref, pts), f.ts_goal)
    return max(min(w, ref.w / 1.15), ref.w / 8.0), "scaling by the measured Ts ratio"


def _next_omegas(f: _Facts, pts: list[_Point]) -> list[tuple[float, str]]:
    """Next crossovers from the readings so far, each with its rule; the first is the pick.

    The pick interpolates once slow and fast readings bracket the window, keeps the
    bandwidth when only a margin failed, and otherwise moves the way the last reading
    asks. The alternatives are the other moves the readings allow.
    """
    up = [p for p in pts if p.direction > 0]
    down = [p for p in pts if p.direction < 0]
    last = pts[-1]
    moves: list[tuple[float, str]] = []
    if up and down:
        b = min(down, key=lambda p: p.w)
        below = [p for p in up if p.w < b.w]
        if below:
            a = max(below, key=lambda p: p.w)
            r = b.w / a.w
            if a.ts and b.ts:
                w = min(max(_secant(a, b, f.ts_goal), a.w * r ** 0.2), a.w * r ** 0.8)
                moves.append((w, "interpolating between the slow and the fast designs"))
            else:
                moves.append((math.sqrt(a.w * b.w), "splitting the bracket in log terms"))
    keep = (last.w, "same bandwidth")
    ups = [_move_up(f, pts)] if up else []
    downs = [_move_down(f, pts)] if down else []
    if last.direction == 0:
        moves += [keep, *ups, *downs]
    elif last.direction > 0:
        moves += [*ups, keep, *downs]
    else:
        moves += [*downs, keep, *ups]
    return moves


def _avoid_zones(f: _Facts, w: float, pts: list[_Point]) -> float:
    """Move a crossover out of a lightly damped pair's band unless both edges failed.

    Below the band the loop must not excite the resonance; above it the lead damps it.
    Without readings the edge whose rule-of-thumb settling time fits the window is taken.
    """
    for a, b in f.zones:
        if not a < w < b:
            continue
        tried_a = any(abs(math.log(p.w / a)) < 0.05 and p.direction > 0 for p in pts)
        tried_b = any(abs(math.log(p.w / b)) < 0.05 and p.direction < 0 for p in pts)
        if tried_a and tried_b:
            return w
        if tried_a or tried_b:
            return b if tried_a else a
        if TS_INTEGRAL / a > f.ts_hi and shape_at(f, b, f.req.phase_margin_min + PM_PAD).effort <= 2:
            return b
        if TS_LEAD_RESONANT / b < f.ts_lo:
            return a
        return a if math.log(w / a) < math.log(b / w) else b
    return w


# --------------------------------------------------------------------------- text

def _g(x: float) -> str:
    return f"{x:.3g}"


def _observe(f: _Facts, a: Any) -> str:
    """One clause about the previous result, with its numbers."""
    perf = getattr(a, "performance", None)
    if perf is None:
        return "The last answer could not be turned into a controller"
    if not perf.stable or perf.settling_time is None:
        worst = max((p.real for p in perf.closed_loop_poles), default=float("nan"))
        where = f" (closed-loop pole at real part {worst:+.3g})" if math.isfinite(worst) else ""
        return f"The loop was unstable{where}"
    pm, pmin = perf.phase_margin, f.req.phase_margin_min
    pm_txt = ("PM is infinite" if math.isinf(pm) else
              f"PM {pm:.1f} deg has {pm - pmin:.1f} deg to spare" if pm >= pmin else
              f"PM {pm:.1f} deg is {pmin - pm:.1f} deg short of {pmin:.3g}")
    ts = perf.settling_time
    if ts > f.ts_hi:
        ts_txt = f"Ts {_g(ts)} s is {(ts - f.ts_hi) / f.ts_hi * 100:.0f}% over the {_g(f.ts_hi)} s limit"
    elif ts < f.ts_lo:
        ts_txt = f"Ts {_g(ts)} s is under the {_g(f.ts_lo)} s minimum"
    else:
        ts_txt = f"Ts {_g(ts)} s is inside [{_g(f.ts_lo)}, {_g(f.ts_hi)}] s"
    text = f"{ts_txt} while {pm_txt}" if pm >= pmin else f"{ts_txt} and {pm_txt}"
    gm = _gm_short(f, perf)
    if gm > 0:
        text += f"; GM {perf.gain_margin:.1f} dB is {gm:.1f} dB short"
    omax = f.req.overshoot_max
    if omax is not None and perf.overshoot is not None and perf.overshoot > omax:
        text += f"; overshoot {perf.overshoot:.0f}% is over {omax:.3g}%"
    return text


def _round(x: float) -> float:
    return float(f"{x:.4g}")


def _knobs(shape: _Shape, w: float) -> list[float]:
    out = [_round(w), _round(min(max(shape.beta_b, 0.0), BETA_B_MAX))]
    if shape.beta_l is not None:
        out.append(_round(min(max(shape.beta_l, 1.0), BETA_L_MAX)))
    return out


def _shape_text(f: _Facts, shape: _Shape, w: float) -> str:
    if shape.how == CANCEL:
        b = _pole_of_first_order(f.plant)
        core = f"beta_b = {_g(shape.beta_b)} puts the PI zero on the pole at -{_g(b)}, leaving L ~ omega_L/s"
        if f.plant.delay:
            core += f" and PM ~ 90 - omega_L*tau = {shape.pm_expected:.0f} deg"
        return core
    g = round(plant_phase_margin(f.plant, w)) + 0
    knobs = f"beta_b = {_g(shape.beta_b)}"
    if shape.beta_l is not None and shape.beta_l > 1.0:
        knobs += f", beta_l = {_g(shape.beta_l)}"
    return (f"G alone leaves {g} deg of phase margin there, so {knobs} ({shape.how}) "
            f"aims PM at {shape.pm_expected:.0f} deg")


def _clip_text(text: str) -> str:
    if len(text) <= MAX_DESIGN_CHARS:
        return text
    cut = text[:MAX_DESIGN_CHARS - 1]
    return cut[:cut.rfind(" ")].rstrip(",;") + "."


def _reach_text(f: _Facts, rng: _Range, shape: _Shape) -> str:
    if rng.reachable:
        return ""
    return (f" No crossover gives {f.req.phase_margin_min:.3g} deg with this structure, so I take the one "
            f"with the most phase ({shape.pm_expected:.1f} deg).")


# --------------------------------------------------------------------------- the expert

def _clamp(w: float, rng: _Range) -> float:
    return min(max(w, rng.lo), rng.hi, OMEGA_MAX)


@dataclass(frozen=True)
class Candidate:
    """One design the expert would consider now: the crossover's rule and the sized knobs."""

    rule: str
    parameter: list[float]
    pm_aim: float


@dataclass(frozen=True)
class _Option:
    w0: float  # the rule's crossover before clamping
    w: float
    shape: _Shape
    rule: str
    stuck: bool = False  # no new design in the direction the readings ask for


@dataclass(frozen=True)
class _Plan:
    """What this iteration's options rest on."""

    pts: list[_Point]  # every reading
    rng: _Range
    pad: float
    stall: tuple[_Point, _Point] | None  # the readings that showed the first split cannot settle


def _is_lead_first(parameter: Sequence[float]) -> bool:
    """Knobs of the second split: a lead with the PI zero above the first split's lowest."""
    return (len(parameter) == 3 and parameter[2] > 1.0 and parameter[1] < BETA_B_START * 0.999
            or len(parameter) == 3 and parameter[2] >= BETA_L_MAX * 0.999 and parameter[1] < BETA_B_EASY * 0.999)


STALL_AFTER = 8  # readings before the first split is given up (every task it solves takes <= 7)


def _inverted(pts: list[_Point]) -> tuple[_Point, _Point] | None:
    """Two readings on the same side of the window where the higher crossover settled slower.

    Then Ts does not fall with omega_L here (the PI zero and the lead move with it), and
    a move against the usual way is backed by a measurement.
    """
    for a in pts:
        for b in pts:
            if (a.direction != 0 and b.direction == a.direction and a.ts is not None and b.ts is not None
                    and b.w > 1.05 * a.w and b.ts >= a.ts):
                return a, b
    return None


def _stall(f: _Facts, pts: list[_Point]) -> tuple[_Point, _Point] | None:
    """Two readings showing that more bandwidth does not settle this loop faster.

    After ``STALL_AFTER`` readings without success, a slow reading and one at a higher
    crossover that came out slower still: the first split's tail (a low PI zero) or its
    ringing grows with the bandwidth, so the bandwidth search alone cannot meet the
    window. Only for the lead agents.
    """
    if not f.lead or len(pts) < STALL_AFTER:
        return None
    for a in pts:
        if a.direction <= 0 or a.ts is None:
            continue
        for b in pts:
            if b.w > 1.05 * a.w and b.ts is not None and b.direction > 0 and b.ts >= a.ts:
                return a, b
    return None


def _options(f: _Facts, history: Sequence[Any]) -> tuple[list[_Option], _Plan]:
    """Every rule's design for this iteration (the expert's pick first), and what they rest on.

    Once two readings show the first split stalls (:func:`_stall`), the bandwidth search
    starts again with the second split, on the readings made with it.
    """
    pts = [p for p in (_read(f, a) for a in history) if p is not None]
    pad = _pm_pad(f, history) if pts else PM_PAD
    valid = [a for a in history if _read(f, a) is not None]
    stall = _stall(f, pts)
    lead_first = stall is not None
    if lead_first:
        own = [p for p, a in zip(pts, valid) if _is_lead_first(list(a.parameter))]
    else:
        own = pts
    rng = feasible_range(f, f.req.phase_margin_min + pad, lead_first)
    rules = _next_omegas(f, own) if own else _first_omegas(f, rng)
    tried = [list(getattr(a, "parameter", []) or []) for a in history]
    out = []
    for w0, rule in rules:
        w = _clamp(w0, rng) if lead_first else _avoid_zones(f, _clamp(w0, rng), own)
        w = _off_axis(f.plant, w)
        shape = shape_at(f, w, rng.pm_goal, lead_first)
        stuck = False
        if pts and _knobs(shape, w) in tried:
            last = (own or pts)[-1]
            way = last.direction if last.ts is not None else 0  # an unstable loop's way is a guess
            w, shape, stuck = _fresh(f, w, rng, tried, way, own or pts, lead_first)
            rule = "the fastest design that keeps the phase margin" if stuck else "a bandwidth not tried yet"
        out.append(_Option(w0, w, shape, rule, stuck))
    return out, _Plan(pts, rng, pad, stall)


def candidates(agent: int, plant: Plant, req: Requirements, history: Sequence[Any]) -> tuple[list[Candidate], int]:
    """The designs each applicable rule gives now, by rising omega_L, and the index of the pick.

    The same rules and sizing as :func:`propose`, so the pick is exactly its answer; the
    others are the alternatives (another rule of thumb, another move) an engineer weighs.
    Identical designs are listed once.
    """
    if agent not in (1, 2, 3, 4, 5, 6):
        raise ValueError(f"agent must be 1-6, got {agent!r}")
    options, _ = _options(_facts(agent, plant, req), history)
    unique: dict[tuple[float, ...], Candidate] = {}
    for o in options:
        knobs = _knobs(o.shape, o.w)
        unique.setdefault(tuple(knobs), Candidate(o.rule, knobs, o.shape.pm_expected))
    ordered = sorted(unique.values(), key=lambda c: c.parameter)
    pick = tuple(_knobs(options[0].shape, options[0].w))
    return ordered, [tuple(c.parameter) for c in ordered].index(pick)


def _first_text(f: _Facts, o: _Option, rng: _Range) -> str:
    w, w0, shape = o.w, o.w0, o.shape
    why = f"Aiming at Ts {_g(f.ts_goal)} s in [{_g(f.ts_lo)}, {_g(f.ts_hi)}] s with {o.rule} gives omega_L = {_g(w)} rad/s"
    if f.plant.delay:
        why += f" (below pi/(4 tau) = {_g(math.pi / 4 / f.plant.delay)})"
    if f.w_unstable > 0 and w > w0 * 1.01:
        why += f", raised to where the phase exists, well above the unstable pole at {_g(f.w_unstable)}"
    elif f.zones and abs(w - w0) > 0.01 * w0:
        why += ", moved off the lightly damped resonance"
    return _clip_text(f"{why}; {_shape_text(f, shape, w)}.{_reach_text(f, rng, shape)}")


def _fresh(f: _Facts, w: float, rng: _Range, tried: list[list[float]], direction: int,
           pts: list[_Point], lead_first: bool = False) -> tuple[float, _Shape, bool]:
    """Nudge a crossover that would repeat an earlier design, never against the readings.

    Without a lead, measured too slow (``direction > 0``) only moves up, too fast only
    down, unless two readings showed Ts rising with omega_L (:func:`_inverted`); anything
    else (an unstable loop, a margin, any lead loop, whose split moves with omega_L)
    either way, the usual one first. Inside the bounds first. Where the bounds block that way, the step goes past
    them with the phase margin aimed at the bare minimum (the pad traded for bandwidth).
    When even that repeats a design, the farthest crossover tried that way is kept and
    the third value says so (``stuck``): the window is out of reach of this structure.
    """
    ks = range(1, 13)
    if f.lead:  # a lead loop's split moves with omega_L, so Ts need not fall as it rises
        direction = 0 if direction > 0 else direction
    if direction > 0 and not _inverted(pts):
        factors = [1.1 ** k for k in ks]
    elif direction < 0 and not _inverted(pts):
        factors = [1.1 ** -k for k in ks]
    else:  # no measured way to go by (or Ts rose with omega_L): either way, the usual one first
        step = 1.1 if direction >= 0 or f.lead else 1 / 1.1
        factors = [x for k in ks for x in (step ** k, step ** -k)]
        direction = 0
    for factor in factors:
        cand = _clamp(w * factor, rng) if rng.reachable else min(w * factor, OMEGA_MAX)
        shape = shape_at(f, cand, rng.pm_goal, lead_first)
        if _knobs(shape, cand) not in tried:
            return cand, shape, False
    bare = f.req.phase_margin_min + 0.05
    for factor in factors:
        cand = min(w * factor, OMEGA_MAX)
        shape = shape_at(f, cand, bare, lead_first)
        if shape.feasible and _knobs(shape, cand) not in tried:
            return cand, shape, False
    if direction == 0:
        return w, shape_at(f, w, rng.pm_goal, lead_first), False
    same_way = [p.w for p in pts if p.direction == direction] or [w]
    far = max(same_way) if direction > 0 else min(same_way)
    far = max(far, w) if direction > 0 else min(far, w)
    shape = shape_at(f, far, bare, lead_first)
    if not shape.feasible:
        shape = shape_at(f, far, rng.pm_goal, lead_first)
    return far, shape, True


def propose(agent: int, plant: Plant, req: Requirements, history: Sequence[Any]) -> Proposal:
    """The next design for ``plant`` under ``req``, given every earlier attempt.

    Parameters
    ----------
    agent : int
        Task-specific agent 1-6; decides the structure (``[omega_L, beta_b]`` for 1, 2, 5,
        ``[omega_L, beta_b, beta_l]`` for 3, 4, 6).
    plant, req : Plant, Requirements
    history : sequence of Attempt
        Earlier iterations, oldest first (anything with ``parameter``, ``performance``
        and ``assessment`` attributes; invalid answers have ``performance`` None).

    Returns
    -------
    Proposal
        Reasoning text (at most 400 characters) and the knobs, rounded to 4 significant
        digits and inside the loop's bounds. The same inputs give the same proposal.
    """
    if agent not in (1, 2, 3, 4, 5, 6):
        raise ValueError(f"agent must be 1-6, got {agent!r}")
    f = _facts(agent, plant, req)
    options, plan = _options(f, history)
    pts, rng, pad = plan.pts, plan.rng, plan.pad
    o = options[0]
    knobs = _knobs(o.shape, o.w)
    if not pts:
        text = _first_text(f, o, rng)
        if history:
            text = _clip_text(f"{_observe(f, history[-1])}, so I start from the rules again. {text}")
        return Proposal(text, knobs)
    w, last_w = o.w, pts[-1].w
    if plan.stall is not None and not any(_is_lead_first(list(a.parameter)) for a in history
                                          if _read(f, a) is not None):
        a, b = plan.stall
        got = f"{_g(b.ts)} s" if b.ts is not None else "an unstable loop"
        text = (f"{_observe(f, history[-1])}. Raising omega_L from {_g(a.w)} to {_g(b.w)} rad/s took Ts from "
                f"{_g(a.ts)} s to {got}, so this split cannot settle in time: I put the PI zero on the crossover, "
                f"the lead for the rest, at omega_L = {_g(w)} rad/s; {_shape_text(f, o.shape, w)}.")
        return Proposal(_clip_text(text), knobs)
    if o.stuck:
        text = (f"{_observe(f, history[-1])}, so I keep omega_L at {_g(w)} rad/s: no other crossover that way keeps "
                f"PM >= {f.req.phase_margin_min:.3g} deg, so the window is out of reach of this structure; "
                f"{_shape_text(f, o.shape, w)}.")
        return Proposal(_clip_text(text), knobs)
    if abs(w - last_w) <= 1e-3 * last_w:
        move = f"keep omega_L at {_g(w)} rad/s"
    else:
        move = f"{'raise' if w > last_w else 'lower'} omega_L from {_g(last_w)} to {_g(w)} rad/s ({o.rule})"
    extra = f" and aim PM {pad:.0f} deg above the minimum" if pad > PM_PAD else ""
    text = (f"{_observe(f, history[-1])}, so I {move}{extra}; {_shape_text(f, o.shape, w)}."
            f"{_reach_text(f, rng, o.shape)}")
    return Proposal(_clip_text(text), knobs)
