"""The expert's bandwidth search: the crossover ``omega_L`` from the settling-time goal, then from readings.

The first crossover comes from rules of thumb (``Ts * omega_L`` per loop kind); later
ones from the measured settling times: a log-log secant while every reading is on one
side of the window, an interpolation once readings bracket it, never against the
readings (:func:`fresh_crossover`), and a second split of the phase for the lead agents
when more bandwidth stops settling faster (:func:`find_stall`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

from controlagent.agents.phase_geometry import (OMEGA_MAX, PM_PAD, Facts, Range, Shape, gm_short, shape_at,
                                                shape_knobs)

LN50 = math.log(50.0)  # 2% settling of a first-order lag, in time constants


@dataclass(frozen=True)
class Point:
    """One measured design, reduced to what the bandwidth search needs."""

    w: float
    ts: float | None  # None: unstable or no settling time
    direction: int  # +1: omega_L must rise, -1: must fall, 0: no move needed for Ts


def read_point(f: Facts, a: Any) -> Point | None:
    """A measured design as the bandwidth search reads it (None for an answer that was not measured)."""
    perf = getattr(a, "performance", None)
    par = list(getattr(a, "parameter", []) or [])
    if perf is None or not par:
        return None
    w = float(par[0])
    if not (math.isfinite(w) and w > 0):
        return None
    ts = perf.settling_time if perf.stable else None
    if ts is None or not math.isfinite(ts):
        return Point(w, None, 1 if f.w_unstable > 0 and not f.plant.delay else -1)
    direction = 1 if ts > f.ts_hi else (-1 if ts < f.ts_lo else 0)
    if direction == 0 and gm_short(f, perf) > 0 and f.w_unstable == 0:
        direction = -1
    return Point(w, ts, direction)


def pm_pad(f: Facts, history: Sequence[Any]) -> float:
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
        if f.w_unstable > 0 and gm_short(f, perf) > 0:
            pad += 3.0
    return min(pad, 179.0 - f.req.phase_margin_min)


#: Rule-of-thumb ``Ts * omega_L`` per loop kind (rad): a first-order-like loop settles in
#: ln 50 time constants; loops that overshoot or carry a slow PI tail take longer.
TS_INTEGRAL = 3.7
TS_LEAD = 8.0
TS_LEAD_RESONANT = 15.0
TS_UNSTABLE_LEAD = 11.0


def _ts_unstable_pi(pm_goal: float) -> float:
    """``Ts * omega_L`` of a PI loop around an unstable pole: more PM needs a lower PI zero."""
    return 8.0 + 12.0 * max(pm_goal - 45.0, 0.0) / 45.0


def first_omegas(f: Facts, rng: Range) -> list[tuple[float, str]]:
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


def _secant(p: Point, q: Point | None, target: float) -> float:
    """Log-log step from point p toward Ts = target, slope from q (default Ts ~ 1/omega)."""
    slope = -1.0
    if q is not None and q.ts and p.ts and q.w != p.w:
        s = math.log(q.ts / p.ts) / math.log(q.w / p.w)
        if s < 0:
            slope = min(max(s, -2.0), -0.5)
    return p.w * math.exp(math.log(target / (p.ts or target)) / slope)


def _nearest(ref: Point, pts: list[Point]) -> Point | None:
    others = [p for p in pts if p is not ref and p.ts and p.w != ref.w]
    return min(others, key=lambda p: abs(math.log(p.w / ref.w))) if others else None


def _move_up(f: Facts, pts: list[Point]) -> tuple[float, str]:
    ref = max((p for p in pts if p.direction > 0), key=lambda p: p.w)
    if ref.ts is None:
        return ref.w * 2.0, "doubling it to get the loop gain above the unstable pole"
    w = _secant(ref, _nearest(ref, pts), f.ts_goal)
    return min(max(w, ref.w * 1.15), ref.w * 8.0), "scaling by the measured Ts ratio"


def _move_down(f: Facts, pts: list[Point]) -> tuple[float, str]:
    ref = min((p for p in pts if p.direction < 0), key=lambda p: p.w)
    if ref.ts is None:
        return ref.w * 0.5, "halving it to get back to a stable loop"
    if ref.ts >= f.ts_lo:
        return ref.w / 1.4, "backing off to buy gain margin"
    w = _secant(ref, _nearest(ref, pts), f.ts_goal)
    return max(min(w, ref.w / 1.15), ref.w / 8.0), "scaling by the measured Ts ratio"


def next_omegas(f: Facts, pts: list[Point]) -> list[tuple[float, str]]:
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


def avoid_zones(f: Facts, w: float, pts: list[Point]) -> float:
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


def clamp(w: float, rng: Range) -> float:
    """``w`` inside the feasible band of crossovers and below the knob bound."""
    return min(max(w, rng.lo), rng.hi, OMEGA_MAX)


@dataclass(frozen=True)
class Option:
    """One rule's design for this iteration: its crossover before and after the bounds, and the shape there."""

    w0: float  # the rule's crossover before clamping
    w: float
    shape: Shape
    rule: str
    stuck: bool = False  # no new design in the direction the readings ask for


STALL_AFTER = 8  # readings before the first split is given up (every task it solves takes <= 7)


def _inverted(pts: list[Point]) -> tuple[Point, Point] | None:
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


def find_stall(f: Facts, pts: list[Point]) -> tuple[Point, Point] | None:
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


def fresh_crossover(f: Facts, w: float, rng: Range, tried: list[list[float]], direction: int,
           pts: list[Point], lead_first: bool = False) -> tuple[float, Shape, bool]:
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
        cand = clamp(w * factor, rng) if rng.reachable else min(w * factor, OMEGA_MAX)
        shape = shape_at(f, cand, rng.pm_goal, lead_first)
        if shape_knobs(shape, cand) not in tried:
            return cand, shape, False
    bare = f.req.phase_margin_min + 0.05
    for factor in factors:
        cand = min(w * factor, OMEGA_MAX)
        shape = shape_at(f, cand, bare, lead_first)
        if shape.feasible and shape_knobs(shape, cand) not in tried:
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
