"""The check of a written bracket against the measured designs: true brackets pass, false ones are named."""

from hypothesis import given, strategies as st

from controlagent.agents.loop import LoopOptions, run_design
from controlagent.agents.proposers import RuleProposer
from controlagent.checks.brackets import MATCH_TOLERANCE, false_brackets
from controlagent.agents.memory import number, round_to
from controleval.generate import generate


def apart(ws: list[float]) -> bool:
    """No two crossovers within twice the match tolerance: each written end names one design."""
    ws = sorted(ws)
    return all(b > a * (1 + 2 * MATCH_TOLERANCE) for a, b in zip(ws, ws[1:]))


crossovers = st.lists(st.floats(1e-3, 1e3).map(lambda x: round_to(x, 2)), min_size=3, max_size=8,
                      unique=True).filter(apart)


def monotone(ws: list[float], cut: int) -> list[tuple[float, int]]:
    """Designs below the cut too slow (+1), the rest too fast (-1): settling time falls as omega_L rises."""
    ws = sorted(ws)
    return [(w, 1 if i < cut else -1) for i, w in enumerate(ws)]


def claim(a: float, b: float) -> str:
    return f"between {number(a)} and {number(b)}: {number(a)}+{number(b)} = {number(a + b)}"


@given(crossovers, st.data())
def test_the_tightest_bracket_is_true_and_every_other_pair_is_named(ws, data):
    ws = sorted(ws)
    cut = data.draw(st.integers(1, len(ws) - 1))
    memory = monotone(ws, cut)
    slow, fast = ws[cut - 1], ws[cut]
    assert false_brackets(claim(slow, fast), memory) == []
    assert false_brackets(claim(fast, slow), memory) == []  # the order of the ends is not a claim
    i, j = data.draw(st.tuples(st.integers(0, len(ws) - 1), st.integers(0, len(ws) - 1)))
    if (min(i, j), max(i, j)) != (cut - 1, cut):
        assert false_brackets(claim(ws[i], ws[j]), memory) == [f"between {number(ws[i])} and {number(ws[j])}"]


@given(st.text(max_size=200), crossovers)
def test_any_text_is_read_without_error(text, ws):
    assert all(s in text for s in false_brackets(text, monotone(ws, 1)))


def test_ends_that_name_no_measured_design_or_a_design_in_the_window_are_not_judged():
    memory = [(0.6, 1), (0.8, 0), (1.2, -1)]
    assert false_brackets("PM between 45 and 60 deg", memory) == []
    assert false_brackets("between 0.6 and 0.8: 0.6+0.8 = 1.4", memory) == []  # 0.8 settles in the window
    assert false_brackets("between 0.6 and 1.2: 0.6+1.2 = 1.8", memory) == []  # 0.8 inside moves nothing
    assert false_brackets("between 1.2 and 1.2: 1.2+1.2 = 2.4", memory) == ["between 1.2 and 1.2"]
    assert false_brackets("between 0.61 and 1.19", memory) == []  # within 1% of a measured crossover
    assert false_brackets(None, memory) == [] and false_brackets("between 1e999 and 2", memory) == []


def test_a_design_measured_on_both_sides_is_no_end_to_judge():
    # two shapes at one crossover, one slow and one fast: that end's side is unknown
    assert false_brackets("between 0.6 and 1.2", [(0.6, 1), (0.6, -1), (1.2, -1)]) == []


class Checked(RuleProposer):
    """The teacher with its answers checked as a sampling model's are: a refusal shows as a resample."""

    samples = True


def test_the_teacher_never_writes_a_bracket_the_memory_contradicts():
    tasks = generate(4242, 4)
    resamples = 0
    for family in tasks.values():
        for t in family:
            result = run_design(t.plant, t.requirements, Checked("stepwise", perturb=0.5),
                                options=LoopOptions(protocol="paper"))
            resamples += result.resamples
    assert resamples == 0
