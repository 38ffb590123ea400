"""The loop-shaping controller family: gain by Python, sign rule, structure, bad knobs."""

import math

import numpy as np
import pytest

from controlagent.errors import ControllerError
from controlagent.control.loopshape import Controller, gain_sign, loop_shaping
from controlagent.control.plant import parse_plant


@pytest.mark.parametrize("text", ["19.95/(s+0.3897)", "3/(s-2)", "4/(s^2+0.4s+4)", "225/(s^3+14.2s^2+46s+40)",
                                  "8.79*exp(-0.14s)/(s+4)", "(s+3)/((s+1)(s-2))"])
@pytest.mark.parametrize("wl, bb, bl", [(0.5, 0.0, None), (3.0, math.sqrt(10), None), (7.0, 2.0, 5.0)])
def test_loop_crosses_zero_db_exactly_at_omega_l(text, wl, bb, bl):
    g = parse_plant(text)
    k = loop_shaping(g, wl, bb, bl)
    assert abs(g.response(wl) * k.response(wl)) == pytest.approx(1.0, rel=1e-12)


def test_structure_matches_spec_formula():
    g = parse_plant("4/(s^2+2s+4)")
    wl, bb, bl = 2.0, 3.0, 4.0
    k = loop_shaping(g, wl, bb, bl)
    kp = 1 / abs(g.response(wl))
    s = 1.7j
    expected = kp * (bb * s + wl) / (s * math.sqrt(bb ** 2 + 1)) * (bl * s + wl) / (s + bl * wl)
    assert np.polyval(k.num, s) / np.polyval(k.den, s) == pytest.approx(expected, rel=1e-12)
    zeros, poles, _ = k.zpk()
    assert sorted(poles.real) == pytest.approx([-bl * wl, 0.0])
    assert sorted(zeros.real) == pytest.approx([-wl / bb, -wl / bl])
    assert k.params == pytest.approx({"omega_L": wl, "beta_b": bb, "beta_l": bl, "Kp": kp})


@pytest.mark.parametrize("text, sign", [("3/(s-2)", 1.0), ("-3/(s+2)", -1.0), ("(s-1)/((s+2)(s+3))", -1.0),
                                        ("(1-s)/(s+2)", 1.0), ("s/(s^2+s+1)", 1.0)])
def test_gain_sign_follows_numerator_constant(text, sign):
    g = parse_plant(text)
    assert gain_sign(g) == sign
    assert math.copysign(1, loop_shaping(g, 1.0, 1.0).params["Kp"]) == sign


@pytest.mark.parametrize("kwargs, message", [
    ({"omega_l": 0.0, "beta_b": 1.0}, "omega_L must be positive"),
    ({"omega_l": -1.0, "beta_b": 1.0}, "omega_L must be positive"),
    ({"omega_l": 1.0, "beta_b": -0.1}, "beta_b must be >= 0"),
    ({"omega_l": 1.0, "beta_b": 1.0, "beta_l": 0.5}, "beta_l must be >= 1"),
    ({"omega_l": float("nan"), "beta_b": 1.0}, "not a finite number"),
    ({"omega_l": 1.0, "beta_b": float("inf")}, "not a finite number"),
    ({"omega_l": 2.0, "beta_b": 1.0}, "sits on a plant pole or zero"),
])
def test_bad_knobs_raise_controller_error(kwargs, message):
    g = parse_plant("(s^2+4)/((s+1)(s+2)(s+3))")
    with pytest.raises(ControllerError, match=message):
        loop_shaping(g, **kwargs)


def test_user_controller_validation():
    k = Controller.from_coeffs([0, 2, 1], [1, 0])
    assert k.num == (2.0, 1.0)
    for num, den, msg in [([1, 2, 3], [1, 0], "improper controller"), ([1], [0], "denominator is zero"),
                          ([0], [1], "numerator is zero"), ([float("nan")], [1], "not finite")]:
        with pytest.raises(ControllerError, match=msg):
            Controller.from_coeffs(num, den)
