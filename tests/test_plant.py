"""Plant parsing, normalisation, classification and every parser error."""

import json
import math

import pytest
from hypothesis import given, strategies as st

from controlagent.errors import PlantError
from controlagent.control.plant import Plant, classify, parse_plant
from controlagent.control.rational import poly_to_str


@pytest.mark.parametrize("text, num, den, delay", [
    ("19.95/(s+0.3897)", (19.95,), (1.0, 0.3897), 0.0),
    ("225/(s^3+14.2s^2+46s+40)", (225.0,), (1.0, 14.2, 46.0, 40.0), 0.0),
    ("8.79*exp(-0.14s)/(s+4)", (8.79,), (1.0, 4.0), 0.14),
    ("10/((s+1)(s-2))", (10.0,), (1.0, -1.0, -2.0), 0.0),
    ("8.79*e^(-0.14*s)/(s+4)", (8.79,), (1.0, 4.0), 0.14),
    ("exp(-0.5s)*2/(3s+6)", (2 / 3,), (1.0, 2.0), 0.5),
    ("(s+2)/(s**2 + 3*s + 2)", (1.0, 2.0), (1.0, 3.0, 2.0), 0.0),
    ("5/(s^2 - 2s + 4)", (5.0,), (1.0, -2.0, 4.0), 0.0),
    ("-3/(s-1)", (-3.0,), (1.0, -1.0), 0.0),
    ("1/(s+1)^2", (1.0,), (1.0, 2.0, 1.0), 0.0),
    ("2e-3/(s + 1e-2)", (2e-3,), (1.0, 1e-2), 0.0),
    ("num=[225] den=[1 14.2 46 40]", (225.0,), (1.0, 14.2, 46.0, 40.0), 0.0),
    ("num=[1, 2] den=[2, 6, 4] delay=0.3", (0.5, 1.0), (1.0, 3.0, 2.0), 0.3),
    ('{"num": [4], "den": [1, 4], "delay": 0.2}', (4.0,), (1.0, 4.0), 0.2),
    ('{"num": [4], "den": [1, 4], "tau": 0.2}', (4.0,), (1.0, 4.0), 0.2),
])
def test_parse_examples(text, num, den, delay):
    g = parse_plant(text)
    assert g.num == pytest.approx(num)
    assert g.den == pytest.approx(den)
    assert g.delay == pytest.approx(delay)


@pytest.mark.parametrize("text, agent", [
    ("19.95/(s+0.3897)", 1),
    ("3/(s-2)", 2),
    ("1/s", 2),
    ("4/(s^2+2s+4)", 3),
    ("10/((s+1)(s-2))", 4),
    ("1/(s^2+1)", 4),
    ("8.79*exp(-0.14s)/(s+4)", 5),
    ("2*exp(-0.1s)/(s-1)", 5),
    ("225/(s^3+14.2s^2+46s+40)", 6),
    ("exp(-0.1s)/(s^2+3s+2)", 6),
])
def test_classification(text, agent):
    assert classify(parse_plant(text)) == agent == parse_plant(text).agent


@pytest.mark.parametrize("text, message", [
    ("1/(s+", "unbalanced parenthesis at column 5"),
    ("1/(s+1))", "unbalanced parenthesis at column 8"),
    ("((s+1)", "unbalanced parenthesis at column 6"),
    ("1/(s+)", "at column 6"),
    ("1/()", "empty parentheses at column 4"),
    ("s^2/(s+1)", "improper plant: numerator degree 2 exceeds denominator degree 1"),
    ("1/0", "division by zero at column 2"),
    ("0/(s+1)", "numerator is zero"),
    ("5", "static gain"),
    ("1/(s+1)*exp(0.1s)", "negative delay"),
    ("1/(s+1)+exp(-s)", "cannot add terms with different delays at column 8"),
    ("1/(s+q)", "unknown name 'q'"),
    ("1/(s+1)^0.5", "not a small integer at column 9"),
    ("1/(s+1)^s", "expected an integer exponent after '^' at column 9"),
    ("1/(s+1)^(s)", "exponent must be a constant integer"),
    ("2/(s#1)", "unexpected character '#' at column 5"),
    ("exp(-s^2)/(s+1)", "exp() must hold a linear term in s"),
    ("", "empty plant description"),
    ("   ", "empty plant description"),
    ("num=[1] den=[0 0]", "denominator is zero"),
    ("num=[nan] den=[1 1]", "num[0] = nan is not finite"),
    ("num=[1] den=[1 inf]", "den[1] = inf is not finite"),
    ("num=[1] den=[1 1] delay=-1", "negative delay"),
    ("num=[1] den=[1 x]", "'x' is not a number"),
    ("num=[1]", "missing den"),
    ("num=[1] den=[1 1] gain=3", "unexpected text"),
    ('{"num": [1], "den": [1, NaN]}', "den[1] = nan is not finite"),
    ('{"num": [1], "den": [1, 2], "delay": -0.5}', "negative delay"),
    ('{"num": [1]}', "missing 'den'"),
    ('{"num": "1", "den": [1, 2]}', "must be a list of numbers"),
    ('{"num": [1], "den": [1, "a"]}', "is not a number"),
    ('{"num": [1], "den": [1, 2]', "invalid JSON plant"),
])
def test_parser_errors(text, message):
    with pytest.raises(PlantError) as exc:
        parse_plant(text)
    assert message in str(exc.value)


def test_parser_never_evaluates_code():
    with pytest.raises(PlantError):
        parse_plant("__import__('os').system('echo pwned')")


def test_round_trip_through_str_and_dict():
    g = parse_plant("8.79*exp(-0.14s)/(s^2+4s+1)")
    again = parse_plant(json.dumps(g.to_dict()))
    assert again == g
    assert parse_plant(str(g)) == g


def test_poly_to_str():
    assert poly_to_str([1.0, -14.2, 0.0, 40.0]) == "s^3 - 14.2s^2 + 40"
    assert poly_to_str([2.0]) == "2"


coef = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False).filter(lambda x: abs(x) > 1e-3)


@given(st.lists(coef, min_size=1, max_size=3), st.lists(coef, min_size=4, max_size=6),
       st.floats(min_value=0, max_value=5))
def test_random_valid_plants_parse(num, den, delay):
    text = f"num=[{' '.join(repr(c) for c in num)}] den=[{' '.join(repr(c) for c in den)}] delay={delay!r}"
    g = parse_plant(text)
    assert g.den[0] == 1.0
    assert all(math.isfinite(c) for c in g.num + g.den)
    assert g.agent in range(1, 7)
    expr = f"({' + '.join(f'({c!r})*s^{len(num) - 1 - i}' for i, c in enumerate(num))})/" \
           f"({' + '.join(f'({c!r})*s^{len(den) - 1 - i}' for i, c in enumerate(den))})"
    h = parse_plant(expr)
    assert h.num == pytest.approx(g.num, rel=1e-9, abs=1e-12)
    assert h.den == pytest.approx(g.den, rel=1e-9, abs=1e-12)


@given(st.text(alphabet="s0123456789.+-*/^()e xp[]=,{}:\"numdelay", max_size=30))
def test_random_text_parses_or_raises_plant_error(text):
    try:
        g = parse_plant(text)
    except PlantError as exc:
        assert str(exc)
    else:
        assert isinstance(g, Plant) and g.delay >= 0 and len(g.num) <= len(g.den)


# ----------------------------------------------------------------------------- issue 17, class 7

def test_python_control_coefficients_are_taken_exactly() -> None:
    import control as ct

    from controlagent.control.plant import as_plant

    g = as_plant(ct.tf([1], [1, 1e6, 1e-7]))
    assert g == parse_plant("1/(s^2 + 1e6 s + 1e-7)")
    assert g.den == (1.0, 1e6, 1e-7) and g.agent == 3  # no integrator appears: second-order stable
    with pytest.raises(PlantError, match="below the 1e-12 limit"):
        as_plant(ct.tf([1], [1, 1e6, 1e-13]))  # refused with a message, as the text form is, never dropped
    with pytest.raises(PlantError, match="below the 1e-12 limit"):
        parse_plant("1/(s^2 + 1e6 s + 1e-13)")


@given(st.lists(st.floats(0.01, 100), min_size=1, max_size=3), st.lists(st.floats(0.01, 100), min_size=1, max_size=3))
def test_python_control_and_scipy_plants_keep_every_coefficient(num: list[float], tail: list[float]) -> None:
    import control as ct
    from scipy import signal

    from controlagent.control.plant import as_plant

    den = [1.0, *tail]
    num = num[: len(den)]
    expected = Plant.from_coeffs(num, den)
    assert as_plant(ct.tf(num, den)) == expected
    assert as_plant(signal.lti(num, den)) == expected


@pytest.mark.parametrize("num, den, delay, message", [
    (("19.95",), (1.0, 0.3897), 0.0, "not a finite float"),
    ((1.0, 2.0, 3.0), (1.0, 1.0), 0.0, "improper"),
    ((1.0,), (2.0, 1.0), 0.0, "monic"),
    ((1.0,), (1.0,), 0.0, "monic"),
    ((), (1.0, 1.0), 0.0, "non-empty"),
    ([1.0], (1.0, 1.0), 0.0, "tuple"),
    ((math.nan,), (1.0, 1.0), 0.0, "finite"),
    ((1.0,), (1.0, 1.0), -1.0, "delay"),
    ((1.0,), (1.0, 1.0), math.inf, "delay"),
    ((0.0,), (1.0, 1.0), 0.0, "numerator is zero"),
    ((1.0,), (1.0, 1e-20), 0.0, "limit"),
])
def test_plant_constructor_checks_its_invariants(num: object, den: object, delay: float, message: str) -> None:
    with pytest.raises(PlantError, match=message):
        Plant(num, den, delay)  # type: ignore[arg-type]


def test_directly_built_improper_plant_never_evaluates() -> None:
    import controlagent as ca

    with pytest.raises(PlantError):
        ca.evaluate(Plant((1.0, 0.0, 0.0), (1.0, 1.0)), ([1], [1, 0]), ca.Requirements(45, 0.1, 10))
