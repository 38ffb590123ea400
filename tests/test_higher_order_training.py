"""Random higher-order training tasks: seeded, mixed, feasible, and apart from the evaluation set."""

import math

import numpy as np
import pytest

from controlagent.control.evaluator import measure
from controlagent.control.loopshape import loop_shaping
from controlagent.control.requirements import assess
from controleval.higher_order import TRAINING_SEED_MIN, curated, training_tasks
from controleval.tasks import dumps_tasks, load_tasks, save_tasks

N = 6


@pytest.fixture(scope="module")
def tasks():
    return training_tasks(1000, N)


def test_same_seed_same_tasks_other_seed_other_tasks(tasks):
    again = training_tasks(1000, N)
    assert again == tasks
    assert dumps_tasks(again) == dumps_tasks(tasks)
    other = training_tasks(1001, N)
    assert [(t.plant.num, t.plant.den) for t in other] != [(t.plant.num, t.plant.den) for t in tasks]
    assert all(a.plant != b.plant for a, b in zip(other, tasks))


def test_shape_ids_and_labels(tasks):
    assert [t.id for t in tasks] == list(range(N))
    assert all(t.type == "higher_order" and t.scenario == "other" and t.agent == 6 for t in tasks)
    assert all(t.plant.order in (3, 4) and t.plant.delay == 0 for t in tasks)
    assert all(t.metadata.split(":")[0] == ("unstable" if t.id % 2 else "stable") for t in tasks)


def test_even_ids_stable_odd_ids_unstable_by_their_poles(tasks):
    for t in tasks:
        worst = float(np.max(t.plant.poles.real))
        assert (worst >= 0) == (t.id % 2 == 1), (t.id, t.plant.poles)
    assert sum(not t.plant.is_stable for t in tasks) == N // 2


def test_every_task_is_proven_feasible_by_its_witness(tasks):
    for t in tasks:
        perf = measure(t.plant, loop_shaping(t.plant, *t.witness))
        assert assess(perf, t.requirements).success, t.metadata
        req = t.requirements
        assert req.settling_time_min < perf.settling_time < req.settling_time_max


def test_requirements_mirror_the_curated_set(tasks):
    for t in tasks:
        req = t.requirements
        assert 40 <= req.phase_margin_min <= 60 and req.phase_margin_min == round(req.phase_margin_min)
        assert req.steadystate_error_max == 1e-4
        assert req.gain_margin_min is None and req.overshoot_max is None
        assert 4 <= req.settling_time_max / req.settling_time_min <= 16.5
        assert 5 <= t.gain_margin_min <= 10 and 5 <= t.overshoot_max <= 20


def test_coefficients_have_six_digits_and_round_trip_through_json(tasks, tmp_path):
    for t in tasks:
        for c in t.plant.num + t.plant.den + t.witness:
            assert float(f"{c:.6g}") == c and not (c == 0 and math.copysign(1, c) < 0)
    save_tasks({"higher_order": tasks}, tmp_path)
    assert load_tasks(tmp_path, ["higher_order"]) == {"higher_order": tasks}


def test_no_training_plant_is_a_curated_one(tasks):
    evaluation = {(p.num, p.den) for p, *_ in curated()}
    assert not any((t.plant.num, t.plant.den) in evaluation for t in tasks)


@pytest.mark.parametrize("seed", [0, 1, 999])
def test_evaluation_seeds_are_refused(seed):
    with pytest.raises(ValueError, match="training seeds start at 1000"):
        training_tasks(seed, 1)


def test_seed_floor_and_empty_request():
    assert TRAINING_SEED_MIN == 1000
    assert training_tasks(TRAINING_SEED_MIN, 0) == []
    with pytest.raises(ValueError, match="n must be >= 0"):
        training_tasks(TRAINING_SEED_MIN, -1)
