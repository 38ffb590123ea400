"""The expert's phase geometry: what the plant's Bode phase says about a crossover.

At a crossover ``omega_L`` the plant leaves some phase margin; the PI zero (``beta_b``)
lags by ``90 - atan(beta_b)`` deg and the lead (``beta_l``) adds ``2 atan(beta_l) - 90``
deg, so knobs are sized for the margin aimed at (:func:`shape_at`), and the band of
crossovers where that is possible is read off a grid (:func:`feasible_range`). The
bounds are the loop's knob bounds (:mod:`controlagent.agents.specs`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from controlagent.agents.specs import BETA_B, BETA_L, LEAD_AGENTS, OMEGA_L
from controlagent.control.evaluator import Performance
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements

OMEGA_MAX = OMEGA_L.high  # the knobs' upper bounds (the loop refuses anything past them)
BETA_B_MAX = BETA_B.high
BETA_L_MAX = BETA_L.high
BETA_B_START = math.sqrt(10.0)
PM_PAD = 3.0  # deg aimed above the required phase margin
LEAD_EASY = 15.0  # lead ratio used before the PI zero is moved down
BETA_B_EASY = 30.0  # PI shape used before the lead grows past LEAD_EASY
CANCEL_OVER = 1.02  # PI zero a little below the plant pole: PM just above 90 deg


@dataclass(frozen=True)
class Facts:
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


def plant_facts(agent: int, plant: Plant, req: Requirements) -> Facts:
    """What the engineer notes before touching a knob: the window, unstable poles, resonances, a frequency scale."""
    lo, hi = req.settling_time_min, req.settling_time_max
    poles = plant.poles
    rhp = [abs(p) for p in poles if p.real >= 0]
    zones = [z for z in (_resonance_zone(plant, p) for p in poles) if z is not None]
    mags = [abs(p) for p in poles if abs(p) > 0]
    if plant.delay:
        mags.append(1.0 / plant.delay)
    w_scale = math.exp(sum(math.log(m) for m in mags) / len(mags)) if mags else 1.0
    return Facts(agent, plant, req, agent in LEAD_AGENTS, lo, hi, ts_goal(lo, hi),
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


def off_axis(plant: Plant, w: float) -> float:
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


CANCEL = "PI zero on the plant pole"


@dataclass(frozen=True)
class Shape:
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


def pole_of_first_order(plant: Plant) -> float:
    """The pole magnitude ``b`` of a first-order plant ``k/(s + b)``, where the cancelling PI zero goes."""
    return float(plant.den[1] / plant.den[0])


def shape_at(f: Facts, w: float, pm_goal: float, lead_first: bool = False) -> Shape:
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


def _lead_first_shape(f: Facts, w: float, pm_goal: float) -> Shape:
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
        return Shape(_tan_deg(90.0 + psi) if psi > -90.0 else 0.0, 1.0, pm_goal, 1,
                      "integral action, no lead needed")
    if lead <= lead_phase(BETA_L_MAX):
        return Shape(LEAD_FIRST_BB, _tan_deg((90.0 + lead) / 2.0), pm_goal, 2, LEAD_FIRST)
    lag = psi - lead_phase(BETA_L_MAX)
    if lag <= pi_phase(BETA_B_MAX):
        return Shape(_tan_deg(90.0 + lag), BETA_L_MAX, pm_goal, 3, "all the lead, PI zero just below")
    pm = mg + pi_phase(BETA_B_MAX) + lead_phase(BETA_L_MAX)
    return Shape(BETA_B_MAX, BETA_L_MAX, pm, 5, "all the phase the structure has")


def _phase_shape(f: Facts, w: float, pm_goal: float) -> Shape:
    """The phase-only sizing behind :func:`shape_at`."""
    mg = plant_phase_margin(f.plant, w)
    if f.agent in (1, 5) and f.plant.order == 1:
        b = pole_of_first_order(f.plant)
        if b > 0 and CANCEL_OVER * w / b <= BETA_B_MAX:
            bb = CANCEL_OVER * w / b
            pm = mg + pi_phase(bb)
            return Shape(bb, None, pm, 0 if pm >= min(pm_goal, 90.0) else 5, CANCEL)
    psi = pm_goal - mg
    bl_none = 1.0 if f.lead else None
    if psi <= -90.0:
        return Shape(0.0, bl_none, mg - 90.0, 0, "pure integral action")
    if not f.lead:
        if psi <= pi_phase(BETA_B_MAX):
            bb = _tan_deg(90.0 + psi)
            return Shape(bb, None, pm_goal, 0 if bb <= 10.0 else 1, "PI zero sized for the phase")
        return Shape(BETA_B_MAX, None, mg + pi_phase(BETA_B_MAX), 5, "PI zero as low as it goes")
    if psi <= pi_phase(BETA_B_START):
        return Shape(_tan_deg(90.0 + psi), 1.0, pm_goal, 0, "integral action, no lead needed")
    lead = psi - pi_phase(BETA_B_START)
    if lead <= lead_phase(LEAD_EASY):
        return Shape(BETA_B_START, _tan_deg((90.0 + lead) / 2.0), pm_goal, 1, "lead for the missing phase")
    lag = psi - lead_phase(LEAD_EASY)
    if lag <= pi_phase(BETA_B_EASY):
        bb = _tan_deg(90.0 + lag)
        return Shape(bb, LEAD_EASY, pm_goal, 1 if bb <= 10.0 else 2, "lead plus a lower PI zero")
    lead = psi - pi_phase(BETA_B_EASY)
    if lead <= lead_phase(BETA_L_MAX):
        return Shape(BETA_B_EASY, _tan_deg((90.0 + lead) / 2.0), pm_goal, 3, "strong lead, low PI zero")
    lag = psi - lead_phase(BETA_L_MAX)
    if lag <= pi_phase(BETA_B_MAX):
        return Shape(_tan_deg(90.0 + lag), BETA_L_MAX, pm_goal, 4, "all the lead, PI zero very low")
    pm = mg + pi_phase(BETA_B_MAX) + lead_phase(BETA_L_MAX)
    return Shape(BETA_B_MAX, BETA_L_MAX, pm, 5, "all the phase the structure has")


def _grid(f: Facts) -> np.ndarray:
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
class Range:
    """Crossovers where the phase aimed at can be supplied (read off the plant's Bode phase)."""

    lo: float
    hi: float
    easy_lo: float  # lowest crossover needing at most a moderate lead
    pm_goal: float  # the phase margin aimed at (relaxed when the first goal is out of reach)
    reachable: bool


def feasible_range(f: Facts, pm_goal: float, lead_first: bool = False) -> Range:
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
            return Range(run[0], run[1], easy[0] if easy else run[0], goal, True)
    best = float(max(grid, key=lambda w: shape_at(f, float(w), pm_goal, lead_first).pm_expected))
    return Range(best, best, best, pm_goal, False)


def gm_short(f: Facts, perf: Performance) -> float:
    """dB missing from the gain margin (0 when not required or met)."""
    gmin = f.req.gain_margin_min
    return 0.0 if gmin is None or perf.gain_margin >= gmin else gmin - perf.gain_margin


def _round(x: float) -> float:
    return float(f"{x:.4g}")


def shape_knobs(shape: Shape, w: float) -> list[float]:
    """The knobs of ``shape`` at crossover ``w``, clipped to their bounds and rounded to 4 significant digits."""
    out = [_round(w), _round(min(max(shape.beta_b, 0.0), BETA_B_MAX))]
    if shape.beta_l is not None:
        out.append(_round(min(max(shape.beta_l, 1.0), BETA_L_MAX)))
    return out


def is_lead_first(parameter: Sequence[float]) -> bool:
    """Knobs of the second split: a lead with the PI zero above the first split's lowest."""
    return (len(parameter) == 3 and parameter[2] > 1.0 and parameter[1] < BETA_B_START * 0.999
            or len(parameter) == 3 and parameter[2] >= BETA_L_MAX * 0.999 and parameter[1] < BETA_B_EASY * 0.999)
