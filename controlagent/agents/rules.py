"""Two rule proposers for the paper protocol, whose every number a small model can work out.

* :func:`stepwise` is the teacher of the paper-protocol specialist. Its answers are made
  of steps a 135M model can learn digit by digit, each written out in its ``design``
  text before the knobs: a first crossover ``12/Ts_max`` (``Ts_max`` to one digit), then doubling or halving
  ``omega_L`` until a slow and a fast design bracket the window, then the middle of the
  bracket; a short phase margin doubles the lead (then the PI shape, then moves
  ``omega_L``: down around a stable plant, up around an unstable one); a stable plant
  that went unstable twice gets pure integral action. Where a faster crossover runs out
  of phase before the response is fast enough (a slow design short of phase, or two
  unstable ones above a slow one), the PI zero goes on the plant's slowest lag
  (``beta_b = omega_L/pole``, no lead: SIMC's integral time) and from then on only the
  crossover moves, the zero kept on the pole. Numbers carry two significant digits.
* :func:`hand_rule` is the floor a model must clear: ``omega_L = 4/Ts`` for a settling
  time in the middle of the window, ``beta_b = 3`` (and ``beta_l = 3``), double
  ``beta_b`` (``beta_l`` on the lead agents) when the phase margin is short, rescale ``omega_L`` by the measured-to-
  wanted settling-time ratio, every number rounded to one significant digit.

Both read only what the paper protocol's prompt shows (the plant, the requirements, the
measured memory); they are pure functions of it. See ``docs/protocols.md``.

>>> from controlagent.control.plant import parse_plant
>>> from controlagent.control.requirements import Requirements
>>> stepwise(1, parse_plant("5/(s+2)"), Requirements(60, 0.5, 3.0), []).design
'start: 12/3 = 4; beta_b 3'
>>> hand_rule(1, parse_plant("5/(s+2)"), Requirements(60, 0.5, 3.0), []).parameter
[2.0, 3.0]
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from controlagent.agents.expert import Proposal
from controlagent.agents.specs import BETA_B, LEAD_AGENTS, OMEGA_L
from controlagent.agents.memory import direction, number, round_to
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements

__all__ = ["hand_rule", "number", "round_to", "stepwise", "verdict"]

OMEGA_MAX = OMEGA_L.high
FIRST = 12.0  # omega_L = FIRST / Ts_max: a settling time near a third of the upper limit
LEAD_DOUBLE_UP_TO = 10.0  # the lead doubles while below this, then the PI shape does
BETA_B_DOUBLE_UP_TO = 30.0
BACK_OFF = 0.7  # omega_L factor when the phase margin is short and the shape is spent
#: The numbers the steps may use that no prompt shows: doubling and halving, FIRST, BACK_OFF.
STEP_CONSTANTS = (2.0, FIRST, BACK_OFF)
#: Every word :func:`stepwise` writes besides the knob names: a text of only these is in its steps.
STEP_WORDS = frozenset({"start", "again", "slow", "fast", "between", "and", "unstable", "twice", "pure",
                        "integral", "PM", "short", "keep", "at", "most", "least", "pole"})


def verdict(perf: Any, req: Requirements, plant: Plant) -> int:
    """Which way ``omega_L`` must move for the settling time: +1 up, -1 down, 0 not at all.

    An unstable loop counts as too fast around a stable plant and too slow around an
    unstable one (its crossover must climb above the unstable pole).
    """
    return direction(perf.settling_time if perf.stable else None, req, plant.is_stable)


def _measured(history: Sequence[Any]) -> list[tuple[list[float], Any]]:
    return [(list(a.parameter), a.performance) for a in history
            if getattr(a, "performance", None) is not None and getattr(a, "parameter", None)]


def _start(agent: int, req: Requirements, again: bool) -> Proposal:
    hi = round_to(req.settling_time_max, 1)
    w, step = _capped(round_to(FIRST / hi, 2), f"12/{number(hi)}")
    lead = agent in LEAD_AGENTS
    shape = "beta_b 3, beta_l 3" if lead else "beta_b 3"
    text = f"{'start again' if again else 'start'}: {step}; {shape}"
    return Proposal(text, [w, 3.0] + ([3.0] if lead else []))


def _capped(w: float, expression: str) -> tuple[float, str]:
    """``w`` within the crossover bound, the step written so that its arithmetic stays true.

    >>> _capped(14000.0, "2*7200")
    (10000.0, '2*7200 = 14000, at most 10000')
    """
    if w <= OMEGA_MAX:
        return w, f"{expression} = {number(w)}"
    return OMEGA_MAX, f"{expression} = {number(w)}, at most {number(OMEGA_MAX)}"


def _unstable_run(history: Sequence[Any]) -> int:
    n = 0
    for a in reversed(history):
        perf = getattr(a, "performance", None)
        if perf is None or perf.stable:
            break
        n += 1
    return n


def _middle(a: float, b: float, why: str | None = None) -> tuple[float, str]:
    """The middle of a bracket, the sum written out first (after ``why``, else ``between a and b``).

    Two significant digits, or more when two would land back on an end of the bracket
    (``between 4.5 and 4.6``: 4.55, not 4.5 again).
    """
    total = round_to(a + b, 4)
    m = round_to(total / 2, 2)
    for digits in (3, 4):
        if m not in (round_to(a, 4), round_to(b, 4)):
            break
        m = round_to(total / 2, digits)
    head = f"between {number(a)} and {number(b)}" if why is None else why
    return m, f"{head}: {number(a)}+{number(b)} = {number(total)}; /2 = {number(m)}"


def _bandwidth(w: float, move: int, plant: Plant, req: Requirements, pts: list[tuple[list[float], Any]],
               why: str) -> tuple[float, str]:
    """Double or halve ``omega_L``, or take the middle once designs on both sides exist."""
    dirs = [(p[0], verdict(perf, req, plant)) for p, perf in pts]
    if move > 0:
        above = [x for x, d in dirs if d < 0 and x > w]
        below = [x for x, d in dirs if d > 0 and above and x < min(above)]
        if above and below:
            a, b = max(below), min(above)
            return _middle(a, b)
        m, step = _capped(round_to(2 * w, 2), f"2*{number(w)}")
        return m, f"{why}: {step}"
    below = [x for x, d in dirs if d > 0 and x < w]
    above = [x for x, d in dirs if d < 0 and below and x > max(below)]
    if above and below:
        return _middle(max(below), min(above))
    m = round_to(w / 2, 2)
    return m, f"{why}: {number(w)}/2 = {number(m)}"


def slowest_lag(plant: Plant) -> float | None:
    """Decay rate of a stable plant's slowest lag, to two digits as its poles line shows it; else None.

    A lag is a real pole or a pair damped enough to act as one (imaginary part below the
    real part: a repeated real pole comes out of the root finder as such a pair); a
    lightly damped pair is a resonance, not a lag.

    >>> from controlagent.control.plant import parse_plant
    >>> slowest_lag(parse_plant("1/((s+2)*(s+0.5))")), slowest_lag(parse_plant("1/((s+1)*(s^2+0.2*s+4))"))
    (0.5, 1.0)
    """
    if not plant.is_stable:
        return None
    rates = [-p.real for p in plant.poles if p.real < 0 and abs(p.imag) < -p.real]
    return round_to(min(rates), 2) if rates else None


#: The PI shapes of the pole-zero steps lie below this ``beta_b`` (the zero above a third of the
#: crossover), where no other step goes: they start at 3 and only double, or drop to 0.
POLE_SHAPE_BELOW = 3.0


def _on_pole(knobs: Sequence[float], pole: float, lead: bool) -> bool:
    """Whether a design has its PI zero on the slowest lag (``beta_b = omega_L/pole`` below 3) and no lead."""
    return (0 < knobs[1] < POLE_SHAPE_BELOW and math.isclose(knobs[1], round_to(knobs[0] / pole, 2), rel_tol=1e-9)
            and (not lead or knobs[2] == 1.0))


def _pole_design(head: str, w: float, pole: float, lead: bool) -> Proposal:
    """The design with crossover ``w`` and its PI zero on the slowest lag, the division written out."""
    bb = round_to(w / pole, 2)
    text = f"pole {number(pole)}: {head}; beta_b {number(w)}/{number(pole)} = {number(bb)}"
    return Proposal(text + (", beta_l 1" if lead else ""), [w, bb] + ([1.0] if lead else []))


def _onto_pole(why: str, w: float, pole: float, lead: bool) -> Proposal:
    """The first design on the slowest lag: at crossover ``w``, or at twice the pole where ``w`` is above 3 times it."""
    if round_to(w / pole, 2) < POLE_SHAPE_BELOW:
        return _pole_design(why, w, pole, lead)
    w = round_to(2 * pole, 2)
    return _pole_design(f"{why}: 2*{number(pole)} = {number(w)}", w, pole, lead)


def _on_pole_step(plant: Plant, req: Requirements, pts: list[tuple[list[float], Any]], pole: float,
                  lead: bool) -> Proposal:
    """The next design on the slowest lag: the crossover alone moves, the zero stays on the pole.

    On this shape a lower crossover buys phase, so a loop that is unstable or short of
    phase is as much too fast as one that settles too soon: the crossover moves to the
    middle between the nearest designs on the pole that were too slow (phase held) and
    too fast (any of the three), or doubles, halves (``0.7*`` when only the phase is short)
    where one side has none yet.
    """
    knobs, perf = pts[-1]
    w = knobs[0]
    mode = [(k[0], q) for k, q in pts if _on_pole(k, pole, lead)]

    def limited(q: Any) -> bool:
        return not q.stable or q.phase_margin < req.phase_margin_min

    slow = [x for x, q in mode if not limited(q) and verdict(q, req, plant) > 0]
    fast = [x for x, q in mode if limited(q) or verdict(q, req, plant) < 0]
    move = -1 if limited(perf) else verdict(perf, req, plant)
    why = "unstable" if not perf.stable else "PM short" if limited(perf) else "slow" if move > 0 else "fast"
    if move == 0:
        return _pole_design("keep", w, pole, lead)
    if move > 0:
        above = [x for x in fast if x > w]
        new, text = _middle(w, min(above), why) if above else _capped(round_to(2 * w, 2), f"{why}: 2*{number(w)}")
    else:
        below = [x for x in slow if x < w]
        if below:
            new, text = _middle(max(below), w, why)
        elif why == "PM short":
            new = round_to(BACK_OFF * w, 2)
            text = f"{why}: 0.7*{number(w)} = {number(new)}"
        else:
            new = round_to(w / 2, 2)
            text = f"{why}: {number(w)}/2 = {number(new)}"
    return _pole_design(text, new, pole, lead)


def stepwise(agent: int, plant: Plant, req: Requirements, history: Sequence[Any], budget: int | None = None) -> Proposal:
    """The paper-protocol teacher's next design; its ``design`` text shows every step.

    Parameters
    ----------
    agent : int
        Task-specific agent 1-6 (``[omega_L, beta_b]`` for 1, 2, 5; a third knob
        ``beta_l`` for 3, 4, 6).
    plant, req : Plant, Requirements
    history : sequence of Attempt
        Earlier iterations, oldest first.
    budget : int, optional
        The loop's iterations in all; every rule is told it, this one does not use it.

    Returns
    -------
    Proposal
        The steps (``"slow: 2*2.3 = 4.6"``) and the knobs, two significant digits each.
    """
    lead = agent in LEAD_AGENTS
    pts = _measured(history)
    last = history[-1] if history else None
    if last is None or getattr(last, "performance", None) is None or not pts:
        return _start(agent, req, again=last is not None)
    knobs, perf = pts[-1]
    knobs = knobs[:3 if lead else 2]
    steps: list[str] = []
    pole = slowest_lag(plant)
    if pole is not None:
        if _on_pole(knobs, pole, lead):
            return _on_pole_step(plant, req, pts, pole, lead)
        slow_held = any(q.stable and q.phase_margin >= req.phase_margin_min and verdict(q, req, plant) > 0
                        for _, q in pts)
        why = ("PM short and slow" if perf.stable and perf.phase_margin < req.phase_margin_min
               and verdict(perf, req, plant) > 0 else "unstable twice" if _unstable_run(history) >= 2 and slow_held
               else None)
        if why is not None:
            return _onto_pole(why, knobs[0], pole, lead)
    if plant.is_stable and _unstable_run(history) >= 2 and (knobs[1] > 0 or (lead and knobs[2] > 1)):
        knobs[1:] = [0.0] + ([1.0] if lead else [])
        return Proposal("unstable twice: pure integral, " + ("beta_b 0, beta_l 1" if lead else "beta_b 0"), knobs)
    move = verdict(perf, req, plant)
    if perf.stable and perf.phase_margin < req.phase_margin_min:
        rhp = plant.stability == "unstable"  # above an unstable pole the phase climbs with frequency
        if lead and knobs[2] < LEAD_DOUBLE_UP_TO:
            knobs[2] = round_to(2 * knobs[2], 2)
            steps.append(f"PM short: beta_l 2*{number(pts[-1][0][2])} = {number(knobs[2])}")
        elif 0 < knobs[1] < BETA_B_DOUBLE_UP_TO or (rhp and 0 < 2 * knobs[1] <= BETA_B.high):
            knobs[1] = round_to(2 * knobs[1], 2)
            steps.append(f"PM short: beta_b 2*{number(pts[-1][0][1])} = {number(knobs[1])}")
        elif plant.is_stable and move == 0:
            w = round_to(BACK_OFF * knobs[0], 2)
            steps.append(f"PM short: 0.7*{number(knobs[0])} = {number(w)}")
            knobs[0] = w
        elif rhp and move == 0:
            knobs[0], step = _capped(round_to(2 * knobs[0], 2), f"2*{number(knobs[0])}")
            steps.append(f"PM short: {step}")
    if move != 0:
        why = ("unstable" if not perf.stable else "slow" if move > 0 else "fast")
        knobs[0], text = _bandwidth(knobs[0], move, plant, req, pts, why)
        steps.append(text)
    if not steps:
        steps.append("keep")
    return Proposal("; ".join(steps), knobs)


def hand_rule(agent: int, plant: Plant, req: Requirements, history: Sequence[Any], budget: int | None = None) -> Proposal:
    """The crude floor: one significant digit, a fixed shape, ratio rescaling (``budget``, as for every rule, unused)."""
    lead = agent in LEAD_AGENTS
    aim = round_to((req.settling_time_min + req.settling_time_max) / 2, 1)
    start = [min(round_to(4 / aim, 1), OMEGA_MAX), 3.0] + ([3.0] if lead else [])
    pts = _measured(history)
    if not pts or getattr(history[-1], "performance", None) is None:
        return Proposal(f"omega_L = 4/{number(aim)}; beta_b 3", start)
    knobs, perf = pts[-1]
    knobs = list(knobs)
    if not perf.stable or perf.settling_time is None:
        knobs[0] = round_to(knobs[0] * (0.5 if plant.is_stable else 2.0), 1)
        return Proposal("unstable: halve omega_L" if plant.is_stable else "unstable: double omega_L", knobs)
    if perf.phase_margin < req.phase_margin_min:
        i = 2 if lead else 1  # the lead agents double their lead, the others the PI shape
        knobs[i] = round_to(min(knobs[i] * 2, 100.0), 1)
    if verdict(perf, req, plant) != 0:
        knobs[0] = min(round_to(knobs[0] * perf.settling_time / aim, 1), OMEGA_MAX)
    return Proposal("rescale omega_L by measured/wanted Ts", knobs)
