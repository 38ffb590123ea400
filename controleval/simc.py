"""SIMC, a classic PI/PID tuner, written in the loop-shaping family (``docs/tuning.md``).

The plant is first cut down to a first- or second-order model with an effective delay
by the half rule (:func:`reduce`); the SIMC rules then give ``Kc``, ``tau_I`` and ``tau_D``
of a series PI/PID from one closed-loop time constant ``tau_c`` (:func:`rules`), by
default equal to the effective delay. The rules themselves live in
:mod:`controlagent.agents.classic` (the expert seeds its search with them) and are
re-exported here. :func:`design` expresses that controller in the
project's family (crossover at the SIMC loop's own crossover, integral and lead zeros at
``1/tau_I`` and ``1/tau_D``), measures it with :func:`controlagent.control.evaluator.measure`, and
detunes ``tau_c`` step by step (:data:`DETUNE`) while the phase margin is short.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controlagent.agents.classic import (BETA_MAX, DETUNE, NO_DELAY_SHARE, Model, SimcError, Tuning, base_tau_c,
                                         candidates, choose, crossover, knobs, reduce, rules)
from controlagent.control.evaluator import Performance, measure
from controlagent.errors import ControlAgentError
from controlagent.control.loopshape import Controller, loop_shaping
from controlagent.control.plant import Plant

__all__ = ["BETA_MAX", "DETUNE", "NO_DELAY_SHARE", "Design", "Model", "SimcError", "Tuning", "base_tau_c",
           "candidates", "choose", "crossover", "design", "knobs", "reduce", "rules"]


@dataclass(frozen=True)
class Design:
    """A SIMC design in the family: the knobs, the controller, its measured performance."""

    knobs: tuple[float, ...]
    controller: Controller
    performance: Performance
    tuning: Tuning
    note: str


def _detuned(plant: Plant, model: Model, pm_min: float, detune: tuple[float, ...]) -> Design | str:
    """The first ``tau_c = f base`` meeting the margin, or why none did."""
    base = base_tau_c(model)
    last = "no detuning step tried"
    for f in detune:
        tuning = rules(model, f * base)
        try:
            kn = knobs(plant, tuning)
            k = loop_shaping(plant, *kn)
            perf = measure(plant, k)
        except (ControlAgentError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            last = str(exc)
            continue
        if perf.stable and perf.phase_margin >= pm_min and perf.settling_time is not None \
                and math.isfinite(perf.settling_time):
            note = (f"SIMC {tuning.kind}: k={model.gain:.4g}, theta={model.theta:.4g}, tau_c={tuning.tau_c:.4g}"
                    f" ({f:g} x {base:.4g}), Kc={tuning.kc:.4g}, tau_I={tuning.tau_i:.4g}, tau_D={tuning.tau_d:.4g}")
            return Design(kn, k, perf, tuning, note)
        last = (f"{tuning.kind}, tau_c = {f:g} x {base:.4g}: " + ("unstable" if not perf.stable else
                f"PM {perf.phase_margin:.3g} deg" if perf.phase_margin < pm_min else "settling not measured"))
    return last


def design(plant: Plant, pm_min: float = 45.0, detune: tuple[float, ...] = DETUNE) -> Design:
    """The SIMC design in the family that settles fastest among :func:`candidates`.

    Each structure is detuned on its own: ``tau_c = f theta`` for the first ``f`` of
    ``detune`` whose loop is stable with ``pm_min`` of phase margin and a measured
    settling time. :class:`SimcError` when the plant is outside the rules or none works.
    """
    found, why = [], []
    for model in candidates(plant):
        got = _detuned(plant, model, pm_min, detune)
        if isinstance(got, str):
            why.append(got)
        else:
            found.append(got)
    if not found:
        raise SimcError(f"no SIMC detuning meets PM >= {pm_min:g} deg ({'; '.join(why)})")
    return min(found, key=lambda d: d.performance.settling_time or math.inf)
