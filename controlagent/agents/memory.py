"""The design memory: every earlier attempt's parameters and measured performance.

The memory keeps numbers, not whole past answers, so prompts stay short (``docs/design-loop.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from controlagent.control.evaluator import Performance
from controlagent.control.loopshape import Controller
from controlagent.control.requirements import Assessment, Requirements, normalised_errors


@dataclass(frozen=True)
class Attempt:
    """One iteration of a design loop.

    ``performance`` and ``assessment`` are None when the answer could not be turned into
    a controller (unparsable, out of bounds); ``error`` then says why.
    """

    parameter: list[float]
    performance: Performance | None = None
    assessment: Assessment | None = None
    controller: Controller | None = None
    design: str = ""
    error: str | None = None

    @property
    def success(self) -> bool:
        return self.assessment is not None and self.assessment.success


def _num(x: float | None, unit: str = "", digits: int = 4) -> str:
    if x is None:
        return "none"
    if math.isinf(x):
        return "inf"
    return f"{x:.{digits}g}{unit}"


def describe_attempt(i: int, a: Attempt, names: Sequence[str]) -> str:
    """One memory line, e.g. ``#2 omega_L=3, beta_b=3.16 -> stable, PM 79.8 deg, Ts 2.99 s: ok``."""
    knobs = ", ".join(f"{n}={v:.4g}" for n, v in zip(names, a.parameter)) or "no parameters"
    if a.performance is None:
        return f"#{i} {knobs} -> rejected: {a.error}"
    p = a.performance
    status = "stable" if p.stable else "UNSTABLE"
    verdict = "meets every requirement" if a.success else "fails " + ", ".join(
        k.replace("_", " ") for k in (a.assessment.failed if a.assessment else []))
    return (f"#{i} {knobs} -> {status}, PM {_num(p.phase_margin, ' deg')}, Ts {_num(p.settling_time, ' s')}, "
            f"overshoot {_num(p.overshoot, '%', 3)}, sse {_num(p.steadystate_error, '', 3)}: {verdict}")


def brief_attempt(i: int, a: Attempt) -> str:
    """A compact memory line, e.g. ``#2 [3, 3.16] PM 79.8 deg, Ts 2.99 s``."""
    knobs = "[" + ", ".join(f"{v:.4g}" for v in a.parameter) + "]"
    if a.performance is None:
        return f"#{i} {knobs} rejected: {a.error}"
    p = a.performance
    if not p.stable:
        return f"#{i} {knobs} unstable"
    return f"#{i} {knobs} PM {_num(p.phase_margin, ' deg')}, Ts {_num(p.settling_time, ' s')}"


def paper_attempt(i: int, a: Attempt, req: Requirements, stable_plant: bool) -> str:
    """A paper-protocol memory line with each figure's verdict, two significant digits.

    E.g. ``#1 [2.3, 3, 3] PM 4.5 deg short, Ts 36 s slow``; an unstable loop or a
    response that never settles reads ``unstable``.
    """
    knobs = "[" + ", ".join(_two(v) for v in a.parameter) + "]"
    if a.performance is None:
        return f"#{i} {knobs} rejected: {a.error}"
    side = _side(a, req)
    if side == "unstable":
        return f"#{i} {knobs} unstable"
    p = a.performance
    pm = "inf" if math.isinf(p.phase_margin) else _two(p.phase_margin)
    short = " short" if p.phase_margin < req.phase_margin_min else ""
    if side == "unmeasured":
        return f"#{i} {knobs} PM {pm} deg{short}, Ts unknown"
    return f"#{i} {knobs} PM {pm} deg{short}, Ts {_two(p.settling_time)} s {side}"


_SIDES = {1: "slow", -1: "fast", 0: "ok"}


def _side(a: Attempt, req: Requirements) -> str:
    """A measured design's settling-time verdict: ``slow``, ``fast``, ``ok``, ``unstable`` or
    ``unmeasured`` (a stable loop whose settling time the evaluator could not measure)."""
    p = a.performance
    if p is not None and p.stable and p.settling_time is None and p.unmeasured:
        return "unmeasured"
    ts = p.settling_time if p is not None and p.stable else None
    if ts is None or not math.isfinite(ts):
        return "unstable"
    return _SIDES[direction(ts, req, plant_stable=True)]  # finite: the plant's stability plays no part


def direction(settling_time: float | None, req: Requirements, plant_stable: bool) -> int:
    """Which way ``omega_L`` must move for the settling time: +1 up, -1 down, 0 not at all.

    An unstable loop (no finite settling time) counts as too fast around a stable plant
    and too slow around an unstable one (its crossover must climb above the unstable pole).

    >>> req = Requirements(60, 1.0, 3.0)
    >>> direction(5.0, req, True), direction(2.0, req, True), direction(None, req, True), direction(None, req, False)
    (1, 0, -1, 1)
    """
    if settling_time is None or not math.isfinite(settling_time):
        return -1 if plant_stable else 1
    return 1 if settling_time > req.settling_time_max else (-1 if settling_time < req.settling_time_min else 0)


def crossover_moves(attempts: Sequence[Attempt], req: Requirements, plant_stable: bool) -> list[tuple[float, int]]:
    """Each measured design's crossover and the move its settling time calls for (:func:`direction`)."""
    return [(a.parameter[0], direction(a.performance.settling_time if a.performance.stable else None,
                                       req, plant_stable))
            for a in attempts if a.performance is not None and a.parameter
            and not (a.performance.stable and a.performance.unmeasured)]


def crossover_order(attempts: Sequence[Attempt], req: Requirements) -> str | None:
    """The measured designs' crossovers in increasing order, each with its verdict.

    The memory lines again, sorted by ``omega_L`` and cut to that knob: a slow and a fast
    design that bracket the window stand next to each other. None below two designs.

    >>> from controlagent.control.evaluator import measure
    >>> from controlagent.control.loopshape import loop_shaping
    >>> from controlagent.control.plant import parse_plant
    >>> g, req = parse_plant("5/(s+2)"), Requirements(60, 0.5, 3.0)
    >>> crossover_order([Attempt([w, 3.0], measure(g, loop_shaping(g, w, 3.0))) for w in (20.0, 0.4, 4.0)], req)
    'By omega_L: 0.4 slow, 4 ok, 20 fast'
    """
    seen = sorted({(round_to(a.parameter[0], 2), _side(a, req)) for a in attempts
                   if a.performance is not None and a.parameter})
    if len(seen) < 2:
        return None
    return "By omega_L: " + ", ".join(f"{number(w)} {side}" for w, side in seen)


def round_to(x: float, digits: int) -> float:
    """``x`` rounded to ``digits`` significant digits (0, inf and NaN unchanged)."""
    if x == 0 or not math.isfinite(x):
        return x
    return float(f"{x:.{digits}g}")


def number(x: float) -> str:
    """Plain decimal text of a number, never scientific: ``140``, ``0.00055``, ``3``."""
    return np.format_float_positional(x, trim="-")


def _two(x: float) -> str:
    """Two significant digits in plain decimals."""
    return number(round_to(x, 2))


def best_attempt(attempts: Sequence[Attempt], req: Requirements) -> Attempt | None:
    """The successful attempt, else the closest *stable* failure (smallest errors), else None.

    An unstable loop is never returned as the closest design: a result with no stable
    attempt has no design to offer (``docs/design-loop.md``).
    """
    scored = []
    for i, a in enumerate(attempts):
        if a.performance is None:
            continue
        if a.success:
            return a
        if not a.performance.stable:
            continue
        err = normalised_errors(a.performance, req)
        ts = err["settling_time_error"]
        scored.append((((ts if ts is not None else 1e9) + abs(err["phase_margin_error"]), i), a))
    return min(scored, key=lambda s: s[0])[1] if scored else None


@dataclass
class DesignMemory:
    """The attempts of one design loop, rendered for the next prompt."""

    names: Sequence[str]
    attempts: list[Attempt] = field(default_factory=list)

    def add(self, attempt: Attempt) -> None:
        self.attempts.append(attempt)

    def render(self, compact: bool = False, paper: tuple[Requirements, bool] | None = None) -> list[str]:
        """Memory lines; ``paper`` = (requirements, plant is stable) gives the paper-protocol form."""
        if paper is not None:
            order = crossover_order(self.attempts, paper[0])
            return [paper_attempt(i + 1, a, *paper) for i, a in enumerate(self.attempts)] + ([order] if order else [])
        if compact:
            return [brief_attempt(i + 1, a) for i, a in enumerate(self.attempts)]
        return [describe_attempt(i + 1, a, self.names) for i, a in enumerate(self.attempts)]
