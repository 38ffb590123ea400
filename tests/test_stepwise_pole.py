"""The teacher's pole-zero shape: the PI zero on the slowest lag when a faster crossover runs out of phase."""

from __future__ import annotations

import pytest

from controlagent.agents.loop import LoopOptions, run_design
from controlagent.agents.memory import Attempt
from controlagent.agents.proposers import RuleProposer
from controlagent.agents.rules import slowest_lag, stepwise
from controlagent.control.evaluator import measure
from controlagent.control.loopshape import loop_shaping
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements
from controleval.tuning import training_tasks


def _attempt(plant, knobs):
    return Attempt(list(knobs), measure(plant, loop_shaping(plant, *knobs)))


def test_a_design_of_the_usual_ladder_is_never_read_as_one_on_the_pole() -> None:
    g = parse_plant("5/(s+2)")  # beta_b 3 at omega_L 6 puts the zero on the pole by coincidence
    p = stepwise(1, g, Requirements(60, 1.0, 1.2), [_attempt(g, [12.0, 3.0]), _attempt(g, [6.0, 3.0])])
    assert not p.design.startswith("pole") and p.parameter[1] == 3.0


def test_the_slowest_lag_is_a_real_pole_or_a_well_damped_pair_never_a_resonance() -> None:
    assert slowest_lag(parse_plant("1/(s+3)^4")) == 3.0  # np.roots splits the repeated pole into pairs near -3
    assert slowest_lag(parse_plant("1/((s+2)*(s^2+0.2*s+0.25))")) == 2.0  # the pair at -0.1±0.49j resonates
    assert slowest_lag(parse_plant("1/(s*(s+1))")) is None  # an integrator: no stable plant
    assert slowest_lag(parse_plant("1/(s^2+0.2*s+4)")) is None


def test_a_slow_design_short_of_phase_puts_the_zero_on_the_slowest_lag() -> None:
    g = parse_plant("exp(-0.5*s)/(s+0.5)")  # delay-dominant: PM falls before the response is fast enough
    req = Requirements(45, 0.5, 6.0)
    first = _attempt(g, [2.0, 3.0])
    assert first.performance.phase_margin < 45 and first.performance.settling_time > 6.0
    p = stepwise(5, g, req, [first])
    # the crossover is above 3 times the pole, so the first design on the pole starts at twice it
    assert p.design == "pole 0.5: PM short and slow: 2*0.5 = 1; beta_b 1/0.5 = 2" and p.parameter == [1.0, 2.0]


def test_on_the_pole_a_short_phase_margin_lowers_the_crossover_and_the_zero_stays() -> None:
    g = parse_plant("1/(s+1)^5")
    req = Requirements(45, 1.0, 20.0)
    on_pole = _attempt(g, [1.0, 1.0, 1.0])  # zero at 1 rad/s, crossover 1 rad/s: far too little phase
    assert not on_pole.performance.stable or on_pole.performance.phase_margin < 45
    p = stepwise(6, g, req, [on_pole])
    w = p.parameter[0]
    assert w < 1.0 and p.parameter[1:] == [round(w / 1.0, 2), 1.0]
    assert p.design.startswith("pole 1: ")


@pytest.mark.parametrize("family", ["lag_chain", "lag_chain_delay", "fopdt", "nmp_chain"])
def test_the_teacher_meets_fresh_draws_of_the_families_it_missed(family) -> None:
    """Training-seed draws (never the shipped tuning tasks): the pole-zero shape reaches them."""
    tasks = training_tasks(1031, 4, (family,))[family]
    solved = 0
    for t in tasks:
        res = run_design(t.plant, t.requirements, RuleProposer("stepwise"),
                         options=LoopOptions(protocol="paper", compact=True))
        solved += res.success
    assert len(tasks) == 4 and solved >= 3
