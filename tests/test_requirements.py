"""Requirement validation, verdicts, feedback sentences and normalised errors."""

import math

import pytest

from controlagent.control.evaluator import measure
from controlagent.errors import RequirementsError
from controlagent.control.loopshape import loop_shaping
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements, assess, normalised_errors, parse_ts_window

DEMO = parse_plant("19.95/(s+0.3897)")


@pytest.mark.parametrize("args, message", [
    ((180, 0.1, 1), "impossible"),
    ((200, 0.1, 1), "impossible"),
    ((-5, 0.1, 1), "must be >= 0"),
    ((45, 2.0, 1.0), "window [2, 1] s is empty"),
    ((45, 1.0, 1.0), "is empty"),
    ((45, -1.0, 1.0), "settling_time_min must be >= 0"),
    ((45, 0.1, float("inf")), "finite number"),
    ((float("nan"), 0.1, 1), "finite number"),
])
def test_impossible_requirements_are_rejected(args, message):
    with pytest.raises(RequirementsError, match=message.replace("[", r"\[").replace("]", r"\]")):
        Requirements(*args)


def test_ts_window_parsing():
    assert parse_ts_window("0.005:3.726") == (0.005, 3.726)
    for bad in ("3", "a:b", "1:2:3"):
        with pytest.raises(RequirementsError):
            parse_ts_window(bad)


def test_demo_design_passes_everything():
    req = Requirements(71.54, 0.005, 3.726, 1e-4, gain_margin_min=6, overshoot_max=10)
    result = assess(measure(DEMO, loop_shaping(DEMO, 3.0, 3.16)), req)
    assert result.success and result.failed == [] and result.feedback() == ""
    assert set(result.verdicts) == {"stability", "phase_margin", "settling_time", "steadystate_error",
                                    "gain_margin", "overshoot"}


def test_too_slow_design_feedback_names_the_failure():
    req = Requirements(45, 0.005, 0.5, 1e-4)
    perf = measure(DEMO, loop_shaping(DEMO, 1.0, 3.16))
    result = assess(perf, req)
    assert not result.success and result.failed == ["settling_time"]
    assert "longer than the allowed 0.5 s" in result.feedback()
    err = normalised_errors(perf, req)
    assert err["settling_time_error"] == pytest.approx((perf.settling_time - 0.5) / (0.5 - 0.005) * 100)
    assert err["phase_margin_error"] == 0.0


def test_too_fast_and_short_margin_feedback():
    req = Requirements(89.0, 2.0, 5.0)
    perf = measure(DEMO, loop_shaping(DEMO, 20.0, 1.0))
    result = assess(perf, req)
    assert set(result.failed) == {"settling_time", "phase_margin"}
    text = result.feedback()
    assert "shorter than the allowed minimum 2 s" in text and "short of the required 89 deg" in text
    err = normalised_errors(perf, req)
    assert err["settling_time_error"] == pytest.approx((2.0 - perf.settling_time) / 3.0 * 100)
    assert err["phase_margin_error"] == pytest.approx((perf.phase_margin - 89) / 89 * 100)
    assert err["phase_margin_error"] < 0


def test_unstable_design_fails_stability_and_settling():
    g = parse_plant("3/(s-2)")
    perf = measure(g, loop_shaping(g, 0.5, 3.0))
    result = assess(perf, Requirements(45, 0.01, 2, 1e-4))
    assert {"stability", "settling_time", "steadystate_error"} <= set(result.failed)
    assert "unstable" in result.feedback()
    assert normalised_errors(perf, Requirements(45, 0.01, 2))["settling_time_error"] is None


def test_from_dict_reads_controleval_keys():
    d = {"phase_margin_min": 50, "settling_time_min": 0.1, "settling_time_max": 2.0,
         "steadystate_error_max": 1e-4, "gain_margin_min": None, "id": 3, "num": [1]}
    req = Requirements.from_dict(d)
    assert req.gain_margin_min is None and req.steadystate_error_max == 1e-4
    assert "phase margin >= 50 deg" in req.describe()
    assert math.isclose(Requirements.from_dict(req.to_dict()).settling_time_max, 2.0)
