"""ControlEval tasks: the authors' ten-file layout, and the seeded generator (docs/controleval.md)."""

import json
import math

import pytest

from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements
from controleval.generate import PARAMETRIC_TYPES, generate
from controleval.tasks import (TASK_TYPES, Task, TaskFileError, dumps_tasks, load_task_file, load_tasks,
                               save_tasks, task_file)


@pytest.fixture(scope="module")
def tasks0():
    return generate(0)


def _bytes(tasks):
    return "".join(dumps_tasks(v) for v in tasks.values())


# --------------------------------------------------------------------------- generator

def test_nine_types_fifty_each_with_ids(tasks0):
    assert tuple(tasks0) == PARAMETRIC_TYPES
    assert "higher_order" not in tasks0
    for ttype, items in tasks0.items():
        assert len(items) == 50
        assert [t.id for t in items] == list(range(50))
        assert all(t.type == ttype for t in items)


def test_generator_is_bit_for_bit_reproducible(tasks0):
    assert _bytes(generate(0)) == _bytes(tasks0)
    assert _bytes(generate(1)) != _bytes(tasks0)


def test_agents_match_the_task_types(tasks0):
    expected = {"first_order_stable": 1, "second_order_stable": 3, "first_order_unstable": 2,
                "second_order_unstable": 4, "first_order_w_delay": 5}
    for ttype, items in tasks0.items():
        agent = next(v for k, v in expected.items() if ttype.startswith(k))
        assert {t.agent for t in items} == {agent}, ttype


def test_stable_modes_share_plant_and_margins(tasks0):
    for family in ("first_order_stable", "second_order_stable"):
        fast, mod, slow = (tasks0[f"{family}_{m}"] for m in ("fast", "moderate", "slow"))
        for a, b, c in zip(fast, mod, slow):
            assert a.plant == b.plant == c.plant
            assert a.requirements.phase_margin_min == b.requirements.phase_margin_min == c.requirements.phase_margin_min
            assert a.gain_margin_min == b.gain_margin_min and a.overshoot_max == c.overshoot_max
            assert (a.scenario, b.scenario, c.scenario) == ("fast", "moderate", "slow")


def _within(x, lo, hi, rtol=1e-5):
    return lo * (1 - rtol) - 1e-12 <= x <= hi * (1 + rtol) + 1e-12


def _check_window(req, scale, lo_range, hi_range):
    assert _within(req.settling_time_min, lo_range[0] * scale, lo_range[1] * scale)
    assert _within(req.settling_time_max, hi_range[0] * scale, hi_range[1] * scale)


def test_first_order_stable_ranges(tasks0):
    windows = {"fast": ((0, 0.001), (0.3, 0.5)), "moderate": ((0.1, 0.5), (1, 5)), "slow": ((5, 10), (20, 30))}
    for mode, (lo_r, hi_r) in windows.items():
        for t in tasks0[f"first_order_stable_{mode}"]:
            (a,), (one, b) = t.plant.num, t.plant.den
            assert one == 1.0 and t.plant.delay == 0
            assert 0.1 <= a <= 20 and 0.1 <= b <= 20
            assert 45 <= t.requirements.phase_margin_min <= 90
            assert t.requirements.steadystate_error_max == 1e-4
            _check_window(t.requirements, 3.0 / b, lo_r, hi_r)


def test_second_order_stable_ranges(tasks0):
    windows = {"fast": ((0, 0.05), (1, 1.5)), "moderate": ((2, 2.5), (3, 4)), "slow": ((4, 5), (6, 10))}
    for mode, (lo_r, hi_r) in windows.items():
        for t in tasks0[f"second_order_stable_{mode}"]:
            (a,), (_, c1, c0) = t.plant.num, t.plant.den
            wn = math.sqrt(c0)
            zeta = c1 / (2 * wn)
            assert 0.1 <= a <= 20
            assert _within(wn, 0.1, 5) and _within(zeta, 0.1, 0.99)
            assert 45 <= t.requirements.phase_margin_min <= 65
            _check_window(t.requirements, 4.0 / (zeta * wn), lo_r, hi_r)


def test_first_order_unstable_ranges(tasks0):
    for t in tasks0["first_order_unstable"]:
        (a,), (_, minus_p) = t.plant.num, t.plant.den
        p = -minus_p
        assert 0.1 <= a <= 20 and 0 <= p <= 20
        assert 45 <= t.requirements.phase_margin_min <= 90
        _check_window(t.requirements, 3.0 / p, (0, 0.001), (0.3, 0.5))


def test_second_order_unstable_ranges(tasks0):
    for t in tasks0["second_order_unstable"]:
        poles = t.plant.poles
        assert 0.1 <= t.plant.num[0] <= 20
        assert 45 <= t.requirements.phase_margin_min <= 65
        if t.id % 2 == 0:
            assert all(p.real > 0 for p in poles) and abs(poles[0].imag) > 0
            wn = abs(poles[0])
            zeta = poles[0].real / wn
            assert _within(wn, 0.1, 5) and _within(zeta, 0.1, 0.99)
            scale = 4.0 / (zeta * wn)
        else:
            stable = [-p.real for p in poles if p.real < 0]
            unstable = [p.real for p in poles if p.real >= 0]
            assert len(stable) == 1 and len(unstable) == 1
            assert _within(stable[0], 0.1, 20) and _within(unstable[0], 0, 20)
            scale = 3.0 / min(stable[0], unstable[0])
        _check_window(t.requirements, scale, (0, 0.05), (1, 1.5))


def test_first_order_delay_ranges(tasks0):
    for t in tasks0["first_order_w_delay"]:
        (a,), (_, b) = t.plant.num, t.plant.den
        theta = t.plant.delay
        assert 0.1 <= a <= 20 and 0.1 <= b <= 20
        assert _within(theta, 0.1 / b, 0.2 / b)
        assert 10 <= t.requirements.phase_margin_min <= 45
        assert t.requirements.steadystate_error_max == 1e-2
        _check_window(t.requirements, theta, (4, 5), (40, 50))


def test_every_task_carries_gain_margin_and_overshoot(tasks0):
    for items in tasks0.values():
        for t in items:
            assert 5 <= t.gain_margin_min <= 10 and 5 <= t.overshoot_max <= 20
            assert t.requirements.gain_margin_min is None and t.requirements.overshoot_max is None
            assert t.requirements_with_gain_margin().gain_margin_min == t.gain_margin_min
            assert t.metadata


# --------------------------------------------------------------------------- layout

def test_save_load_round_trip_is_exact(tmp_path, tasks0):
    written = save_tasks(tasks0, tmp_path)
    assert sorted(p.name for p in written) == sorted(f"{t}_data.json" for t in PARAMETRIC_TYPES)
    loaded = load_tasks(tmp_path)
    assert loaded == tasks0
    again = tmp_path / "again"
    save_tasks(loaded, again)
    for t in PARAMETRIC_TYPES:
        assert task_file(again, t).read_bytes() == task_file(tmp_path, t).read_bytes()


def test_saved_entries_use_the_authors_keys(tmp_path, tasks0):
    save_tasks(tasks0, tmp_path)
    delay = json.loads(task_file(tmp_path, "first_order_w_delay").read_text())[0]
    plain = json.loads(task_file(tmp_path, "first_order_stable_fast").read_text())[0]
    keys = {"id", "num", "den", "phase_margin_min", "settling_time_min", "settling_time_max",
            "steadystate_error_max", "gain_margin_min", "overshoot_max", "metadata", "scenario"}
    assert set(plain) == keys
    assert set(delay) == keys | {"tau"}


def test_generic_save_handles_higher_order_and_witness(tmp_path):
    plant = Plant.from_coeffs([225], [1, 14.2, 46, 40])
    task = Task("higher_order", 7, plant, Requirements(50, 0.1, 3.0, 1e-4), 6.0, 10.0, "hand-made", "other",
                witness=(5.694, 3.162, 3.749))
    save_tasks({"higher_order": [task]}, tmp_path)
    assert load_tasks(tmp_path) == {"higher_order": [task]}
    entry = json.loads(task_file(tmp_path, "higher_order").read_text())[0]
    assert entry["witness"] == [5.694, 3.162, 3.749] and "tau" not in entry


SAMPLE_STABLE = """[
  {"id": 0, "num": [19.95], "den": [1, 0.3897], "phase_margin_min": 71.54,
   "settling_time_min": 0.005, "settling_time_max": 3.726, "steadystate_error_max": 0.0001,
   "gain_margin_min": 6.2, "overshoot_max": 11.0, "metadata": "demo plant", "scenario": "fast"},
  {"id": 1, "num": [4], "den": [2, 1], "phase_margin_min": 60,
   "settling_time_min": 0.001, "settling_time_max": 2, "steadystate_error_max": 0.0001,
   "gain_margin_min": 7, "overshoot_max": 10, "metadata": "", "scenario": "fast"}
]"""

SAMPLE_DELAY = """[
  {"id": 3, "num": [8.79], "den": [1, 4], "tau": 0.14, "phase_margin_min": 30,
   "settling_time_min": 0.6, "settling_time_max": 6.5, "steadystate_error_max": 0.01,
   "gain_margin_min": 5.5, "overshoot_max": 15, "metadata": "first order with delay", "scenario": "other"}
]"""


def test_loads_a_hand_written_authors_directory(tmp_path, caplog):
    (tmp_path / "first_order_stable_fast_data.json").write_text(SAMPLE_STABLE)
    (tmp_path / "first_order_w_delay_data.json").write_text(SAMPLE_DELAY)
    (tmp_path / "notes.txt").write_text("not a task file")
    with caplog.at_level("INFO", logger="controleval.tasks"):
        tasks = load_tasks(tmp_path)
    assert list(tasks) == ["first_order_stable_fast", "first_order_w_delay"]
    assert "missing" in caplog.text and "second_order_unstable" in caplog.text
    demo, half = tasks["first_order_stable_fast"]
    assert demo.plant == Plant.from_coeffs([19.95], [1, 0.3897]) and demo.agent == 1
    assert demo.requirements == Requirements(71.54, 0.005, 3.726, 1e-4)
    assert (demo.gain_margin_min, demo.overshoot_max, demo.metadata) == (6.2, 11.0, "demo plant")
    assert half.plant.den == (1.0, 0.5) and half.plant.num == (2.0,)
    (delayed,) = tasks["first_order_w_delay"]
    assert delayed.id == 3 and delayed.plant.delay == 0.14 and delayed.agent == 5
    assert delayed.requirements.steadystate_error_max == 0.01


def test_scenario_defaults_from_the_file_name(tmp_path):
    entry = json.loads(SAMPLE_STABLE)[0]
    del entry["scenario"], entry["metadata"], entry["gain_margin_min"], entry["overshoot_max"]
    (tmp_path / "second_order_stable_slow_data.json").write_text(json.dumps([entry]))
    (task,) = load_tasks(tmp_path)["second_order_stable_slow"]
    assert task.scenario == "slow" and task.metadata == "" and task.gain_margin_min is None


def test_empty_directory_names_the_expected_files(tmp_path):
    with pytest.raises(TaskFileError, match="no ControlEval files.*higher_order_data.json"):
        load_tasks(tmp_path)
    with pytest.raises(TaskFileError, match="not a directory"):
        load_tasks(tmp_path / "nowhere")


def _entry(**change):
    e = json.loads(SAMPLE_STABLE)[0]
    e.update(change)
    return {k: v for k, v in e.items() if v is not _DROP}


_DROP = object()


@pytest.mark.parametrize("bad, message", [
    (_entry(id=_DROP), "missing key.*id"),
    (_entry(settling_time_max=_DROP), "missing key.*settling_time_max"),
    (_entry(id="zero"), "'id' must be an integer"),
    (_entry(num="19.95"), "'num' must be a list"),
    (_entry(den=[0, 0]), "denominator is zero"),
    (_entry(phase_margin_min="high"), "'phase_margin_min' must be a finite number"),
    (_entry(settling_time_min=5.0, settling_time_max=1.0), "window .* is empty"),
    (_entry(scenario="quick"), "'scenario' must be one of"),
    (_entry(witness=[1, "x"]), "'witness' must be a list"),
    ("just text", "must be a JSON object"),
])
def test_malformed_entries_name_file_and_index(tmp_path, bad, message):
    path = tmp_path / "first_order_stable_fast_data.json"
    good = json.loads(SAMPLE_STABLE)[0]
    path.write_text(json.dumps([good, bad]))
    with pytest.raises(TaskFileError, match=message) as err:
        load_tasks(tmp_path)
    assert "first_order_stable_fast_data.json [index 1]" in str(err.value)


def test_malformed_files(tmp_path):
    path = tmp_path / "first_order_unstable_data.json"
    path.write_text("{not json")
    with pytest.raises(TaskFileError, match="first_order_unstable_data.json: not valid JSON"):
        load_task_file(path)
    path.write_text('{"id": 0}')
    with pytest.raises(TaskFileError, match="must hold a JSON list"):
        load_task_file(path)
    delay = json.loads(SAMPLE_DELAY)[0]
    del delay["tau"]
    path = tmp_path / "first_order_w_delay_data.json"
    path.write_text(json.dumps([delay]))
    with pytest.raises(TaskFileError, match=r"\[index 0\]: missing key.*tau"):
        load_task_file(path)
    stable = json.loads(SAMPLE_STABLE)
    stable[1]["id"] = 0
    path = tmp_path / "first_order_stable_slow_data.json"
    path.write_text(json.dumps(stable))
    with pytest.raises(TaskFileError, match=r"\[index 1\]: id 0 already used at index 0"):
        load_task_file(path)


def test_save_refuses_tasks_of_another_type(tmp_path, tasks0):
    with pytest.raises(TaskFileError, match="another type"):
        save_tasks({"first_order_unstable": tasks0["first_order_stable_fast"][:2]}, tmp_path)


def test_task_types_are_the_ten_files():
    assert len(TASK_TYPES) == 10 and TASK_TYPES[-1] == "higher_order"
