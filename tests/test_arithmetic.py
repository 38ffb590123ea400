"""The check of a model's written steps: right results pass, wrong ones are named."""

import math

from hypothesis import given, strategies as st

from controlagent.agents.rules import stepwise
from controlagent.checks.arithmetic import digits, slips
from controlagent.agents.memory import number, round_to
from controlagent.control.plant import parse_plant
from controlagent.control.requirements import Requirements

positive = st.floats(1e-4, 1e4, allow_nan=False, allow_infinity=False).map(lambda x: round_to(x, 2))


@given(positive, positive, st.sampled_from("+*/"))
def test_a_result_rounded_to_two_digits_is_never_a_slip(a, b, op):
    exact = {"+": a + b, "*": a * b, "/": a / b}[op]
    assert slips(f"step: {number(a)}{op}{number(b)} = {number(round_to(exact, 2))}") == []


@given(positive, positive, st.floats(1.2, 5.0))
def test_a_result_off_by_more_than_its_rounding_is_named(a, b, factor):
    wrong = round_to((a + b) * factor, 3)
    text = f"{number(a)}+{number(b)} = {number(wrong)}"
    assert slips(f"between {number(a)} and {number(b)}: {text}; /2 = {number(wrong / 2)}") == [text]


@given(positive, positive)
def test_a_sum_rounded_to_one_digit_is_named_when_two_digits_differ(a, b):
    exact = a + b
    one = round_to(exact, 1)
    if math.isclose(one, round_to(exact, 2), rel_tol=1e-9) or abs(one - exact) <= 0.5 * 10 ** (
            math.floor(math.log10(exact)) - 1) * (1 + 1e-9):
        return  # one digit is also the two-digit rounding (or a tie of it, as slips reads ties)
    text = f"{number(a)}+{number(b)} = {number(one)}"
    assert slips(f"between {number(a)} and {number(b)}: {text}") == [text]


def test_digits_counts_what_is_written():
    assert [digits(t) for t in ("9", "9.5", "0.090", "130", "100", "1e-5", "8.841e-05")] == [1, 2, 2, 2, 1, 1, 4]
    assert slips("between 4.5 and 5: 4.5+5 = 9; /2 = 4.5") == ["4.5+5 = 9"]
    assert slips("between 4.5 and 6: 4.5+6 = 10; /2 = 5") == []  # 10.5 to two digits ties at 10
    assert slips("between 3 and 4.5: 3+4.5 = 7.5; /2 = 3.8") == []


@given(st.text(max_size=200))
def test_any_text_is_read_without_error(text):
    assert all(isinstance(s, str) and s in text for s in slips(text))


def test_the_halving_after_a_sum_is_checked_and_prose_is_ignored():
    assert slips("between 0.96 and 1: 0.96+1 = 1.96; /2 = 0.05") == ["= 1.96; /2 = 0.05"]
    assert slips("PM short: beta_l 2*3 = 6; slow: 2*0.4 = 0.8") == []
    assert slips("omega_L near 3.9/Ts, about 1e-5/2 = 5e-6") == []
    assert slips(None) == [] and slips("no steps at all") == []


def test_the_teacher_writes_no_slip_even_at_the_crossover_bound():
    g, req = parse_plant("1/(s-2000)"), Requirements(60, 0.0001, 0.0009)
    first = stepwise(1, g, req, [])
    assert first.parameter[0] == 10000 and slips(first.design) == []
    assert "at most 10000" in first.design
