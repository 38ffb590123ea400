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

This module orchestrates; the jobs live in their own modules: the phase geometry
(:mod:`controlagent.agents.phase_geometry`), the bandwidth search
(:mod:`controlagent.agents.bandwidth`) and the design text (:mod:`controlagent.agents.narration`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

from controlagent.agents.bandwidth import (Option, Point, avoid_zones, clamp, find_stall, first_omegas, fresh_crossover,
                                           next_omegas, pm_pad, read_point)
from controlagent.agents.family_search import measured, search
from controlagent.agents.narration import (MAX_DESIGN_CHARS, clip_text, first_text, found_rule, found_text, no_design_rule,
                                           no_design_text, observe, reach_text, shape_text, sig3)
from controlagent.agents.phase_geometry import (PM_PAD, Facts, Range, feasible_range, is_lead_first, off_axis, plant_facts,
                                                shape_at, shape_knobs)
from controlagent.agents.specs import AGENTS, check_agent
from controlagent.agents.memory import Attempt
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements

__all__ = ["MAX_DESIGN_CHARS", "Attempt", "Candidate", "Proposal", "candidates", "propose"]


@dataclass(frozen=True)
class Proposal:
    """One answer of the expert: reasoning text and the knobs for Python to realise."""

    design: str
    parameter: list[float]


@dataclass(frozen=True)
class Candidate:
    """One design the expert would consider now: the crossover's rule and the sized knobs."""

    rule: str
    parameter: list[float]
    pm_aim: float


@dataclass(frozen=True)
class _Plan:
    """What this iteration's options rest on."""

    pts: list[Point]  # every reading
    rng: Range
    pad: float
    stall: tuple[Point, Point] | None  # the readings that showed the first split cannot settle


def _options(f: Facts, history: Sequence[Any]) -> tuple[list[Option], _Plan]:
    """Every rule's design for this iteration (the expert's pick first), and what they rest on.

    Once two readings show the first split stalls (:func:`find_stall`), the bandwidth search
    starts again with the second split, on the readings made with it.
    """
    pts = [p for p in (read_point(f, a) for a in history) if p is not None]
    pad = pm_pad(f, history) if pts else PM_PAD
    valid = [a for a in history if read_point(f, a) is not None]
    stall = find_stall(f, pts)
    lead_first = stall is not None
    if lead_first:
        own = [p for p, a in zip(pts, valid) if is_lead_first(list(a.parameter))]
    else:
        own = pts
    rng = feasible_range(f, f.req.phase_margin_min + pad, lead_first)
    rules = next_omegas(f, own) if own else first_omegas(f, rng)
    tried = [list(getattr(a, "parameter", []) or []) for a in history]
    out = []
    for w0, rule in rules:
        w = clamp(w0, rng) if lead_first else avoid_zones(f, clamp(w0, rng), own)
        w = off_axis(f.plant, w)
        shape = shape_at(f, w, rng.pm_goal, lead_first)
        stuck = False
        if pts and shape_knobs(shape, w) in tried:
            last = (own or pts)[-1]
            way = last.direction if last.ts is not None else 0  # an unstable loop's way is a guess
            w, shape, stuck = fresh_crossover(f, w, rng, tried, way, own or pts, lead_first)
            rule = "the fastest design that keeps the phase margin" if stuck else "a bandwidth not tried yet"
        out.append(Option(w0, w, shape, rule, stuck))
    return out, _Plan(pts, rng, pad, stall)


def candidates(agent: int, plant: Plant, req: Requirements, history: Sequence[Any],
               budget: int | None = None) -> tuple[list[Candidate], int]:
    """The designs each applicable rule gives now, by rising omega_L, and the index of the pick.

    The same rules and sizing as :func:`propose`, so the pick is exactly its answer (the
    family search's design, a row of its own, when that answers); the others are the
    alternatives (another rule of thumb, another move) an engineer weighs. Identical
    designs are listed once.
    """
    check_agent(agent)
    options, proposal, extra = _decide(plant_facts(agent, plant, req), history, budget)
    unique: dict[tuple[float, ...], Candidate] = {}
    if extra is not None:
        unique[tuple(proposal.parameter)] = extra
    for o in options:
        knobs = shape_knobs(o.shape, o.w)
        unique.setdefault(tuple(knobs), Candidate(o.rule, knobs, o.shape.pm_expected))
    ordered = sorted(unique.values(), key=lambda c: c.parameter)
    return ordered, [tuple(c.parameter) for c in ordered].index(tuple(proposal.parameter))


def propose(agent: int, plant: Plant, req: Requirements, history: Sequence[Any], budget: int | None = None) -> Proposal:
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
    budget : int, optional
        Iterations of the loop in all (default: the agent's, :data:`~controlagent.agents.specs.AGENTS`);
        on the last one, or once the bandwidth search has stalled, the family search answers
        (:mod:`controlagent.agents.family_search`).

    Returns
    -------
    Proposal
        Reasoning text (at most 400 characters) and the knobs, rounded to 4 significant
        digits and inside the loop's bounds. The same inputs give the same proposal.
    """
    check_agent(agent)
    return _decide(plant_facts(agent, plant, req), history, budget)[1]


def _own(f: Facts, history: Sequence[Any], options: list[Option], plan: _Plan) -> Proposal:
    """The bandwidth search's answer: the first option, with the text that explains it."""
    pts, rng, pad = plan.pts, plan.rng, plan.pad
    o = options[0]
    knobs = shape_knobs(o.shape, o.w)
    if not pts:
        text = first_text(f, o, rng)
        if history:
            text = clip_text(f"{observe(f, history[-1])}, so I start from the rules again. {text}")
        return Proposal(text, knobs)
    w, last_w = o.w, pts[-1].w
    if plan.stall is not None and not any(is_lead_first(list(a.parameter)) for a in history
                                          if read_point(f, a) is not None):
        a, b = plan.stall
        got = f"{sig3(b.ts)} s" if b.ts is not None else "an unstable loop"
        text = (f"{observe(f, history[-1])}. Raising omega_L from {sig3(a.w)} to {sig3(b.w)} rad/s took Ts from "
                f"{sig3(a.ts)} s to {got}, so this split cannot settle in time: I put the PI zero on the crossover, "
                f"the lead for the rest, at omega_L = {sig3(w)} rad/s; {shape_text(f, o.shape, w)}.")
        return Proposal(clip_text(text), knobs)
    if o.stuck:
        text = (f"{observe(f, history[-1])}, so I keep omega_L at {sig3(w)} rad/s: no other crossover that way keeps "
                f"PM >= {f.req.phase_margin_min:.3g} deg, so the window is out of reach of this structure; "
                f"{shape_text(f, o.shape, w)}.")
        return Proposal(clip_text(text), knobs)
    if abs(w - last_w) <= 1e-3 * last_w:
        move = f"keep omega_L at {sig3(w)} rad/s"
    else:
        move = f"{'raise' if w > last_w else 'lower'} omega_L from {sig3(last_w)} to {sig3(w)} rad/s ({o.rule})"
    extra = f" and aim PM {pad:.0f} deg above the minimum" if pad > PM_PAD else ""
    text = (f"{observe(f, history[-1])}, so I {move}{extra}; {shape_text(f, o.shape, w)}."
            f"{reach_text(f, rng, o.shape)}")
    return Proposal(clip_text(text), knobs)


def _stalled(f: Facts, history: Sequence[Any], option: Option, own: Proposal, budget: int) -> str | None:
    """Why the bandwidth search counts as stalled or failed now, or None while it goes on.

    Only after a measured reading: on the last iteration of the budget, when the search
    keeps a crossover because nothing new is left that way, or when its answer would
    repeat a measured design.
    """
    if len(history) >= budget - 1:
        return "this is the last iteration of the budget"
    if option.stuck:
        return "no new crossover that way keeps the margin"
    if own.parameter in [list(getattr(a, "parameter", []) or []) for a in history]:
        return "it would repeat a measured design"
    return None


def _decide(f: Facts, history: Sequence[Any], budget: int | None) -> tuple[list[Option], Proposal, Candidate | None]:
    """The options, the answer, and the family search's row when it answers instead of the bandwidth search.

    The family search (:func:`~controlagent.agents.family_search.search`) answers only
    once the bandwidth search has stalled (:func:`_stalled`) and its own answer, measured,
    would not meet the requirements; a run the bandwidth search solves is left as it was.
    When the search found no design, its closest trade-off answers, once before the last
    iteration (the bandwidth search goes on after it) and again on the last one.
    """
    options, plan = _options(f, history)
    own = _own(f, history, options, plan)
    why = _stalled(f, history, options[0], own, AGENTS[f.agent].budget if budget is None else budget) \
        if plan.pts else None
    if why is None or measured(f, own.parameter).success:
        return options, own, None
    tried = [list(getattr(a, "parameter", []) or []) for a in history]
    found = search(f, [k for k in tried if k])
    trial = found.best if found.success else (found.closest or found.best)
    if trial is None or trial.performance is None:
        return options, own, None
    if found.success:
        text, rule = found_text(f, history[-1], why, found, trial), found_rule(trial)
    else:
        last = why == "this is the last iteration of the budget"
        if not last and list(trial.knobs) in tried:
            return options, own, None
        text, rule = no_design_text(f, history[-1], why, found, trial), no_design_rule(f, found, trial)
    proposal = Proposal(text, list(trial.knobs))
    return options, proposal, Candidate(rule, proposal.parameter, trial.performance.phase_margin)
