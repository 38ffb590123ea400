"""What a model's written design steps claim, checked against its answer and its prompt.

In the paper protocol the model writes the steps that give each knob
(``PM short: beta_b 2*24 = 48; slow: 2*480 = 960``) and then the knobs themselves. Two
slips of a small model are checked here, as :mod:`controlagent.checks.arithmetic` checks the
results of the steps (``docs/design-loop.md``):

* :func:`mismatches`: a knob whose value is not the one its steps give (the steps double
  ``omega_L`` and the answer copies ``beta_b`` from it), or, when no step names it, not the
  value of the design before;
* :func:`ungrounded`: an operand that is neither a number the prompt shows (at the
  precision either writes it), nor a result written earlier in the same text, nor a
  constant of the step language (``12/Ts_max``, doubling, halving);
* :func:`wrong_way`: a crossover moved against the verdict of the last measured design
  (up from a design that was too fast, or unstable around a stable plant; down from one
  that was too slow, or unstable around an unstable plant).

They hold only for a text in the step language (:func:`in_steps`): prose reasons in its own
way and is not judged by them. Each names the defect so the loop can ask again; none
supplies a number.

>>> names = ("omega_L", "beta_b")
>>> mismatches("slow: 2*480 = 960", [960, 480], [480, 48], names)
['beta_b 480 where the steps give 48']
>>> ungrounded("start: 12/0.1 = 120; beta_b 3", "Ts in [0.0001881, 0.08994] s", (2.0, 12.0))
['0.1']
>>> wrong_way("unstable: 2*8 = 16", 16.0, [(4.0, 1), (8.0, -1)])
['omega_L 16 above 8, whose loop calls for a lower one']
"""

from __future__ import annotations

import math
import re
from typing import Collection, Sequence

from controlagent.checks.arithmetic import digits

__all__ = ["claimed", "in_steps", "mismatches", "step_defects", "ungrounded", "wrong_way"]

#: Relative distance within which a knob equals the value its steps give (two digits written).
CLAIM_TOLERANCE = 0.01

_NUM = r"(\d+(?:\.\d+)?)"
_LAST_NUM = re.compile(_NUM + r"(?![\d.])")
_SEGMENTS = re.compile(r"[;,]")
_CLAMP = re.compile(r"\s*at (?:most|least)\s+" + _NUM)
# The two operands of "a op b =", and the operand of "= c; /2 =" (an operation on c).
_OPERANDS = re.compile(r"(?<![\w.-])" + _NUM + r"\s*[-+*/]\s*" + _NUM + r"\s*=")
_CHAINED = re.compile(r"=\s*" + _NUM + r"\s*;\s*[*/]\s*" + _NUM + r"\s*=")
_RESULT = re.compile(r"=\s*" + _NUM)
_SHOWN = re.compile(r"(?<![\w.])(\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)")
_WORD = re.compile(r"[A-Za-z_]+")
# A bracket is judged as one; a start restarts; on the pole-zero shape a lower crossover buys phase.
_NOT_JUDGED_WAY = re.compile(r"\b(between|start|pole)\b")


def in_steps(text: str, words: Collection[str]) -> bool:
    """Whether every word of ``text`` is one of ``words`` (the step language and the knob names).

    >>> in_steps("PM short: beta_b 2*24 = 48", {"PM", "short", "beta_b"})
    True
    >>> in_steps("Increase beta_b to 48 for more phase", {"PM", "short", "beta_b"})
    False
    """
    return isinstance(text, str) and all(w in words for w in _WORD.findall(text))


def _name(knob: str) -> re.Pattern[str]:
    return re.compile(r"\b" + re.escape(knob) + r"\b")


def claimed(text: str, names: Sequence[str]) -> dict[int, float]:
    """The value the steps of ``text`` leave each knob at, by knob index (unnamed knobs absent).

    A step is a piece between ``;`` or ``,``. One that names a knob other than the first
    (``beta_b 2*24 = 48``, ``beta_l 3``) gives that knob its last number; one that names
    none and writes ``=`` gives the first knob (the crossover) its last result;
    ``at most N`` or ``at least N`` right after a step replaces what that step gave.

    >>> claimed("between 3 and 6: 3+6 = 9; /2 = 4.5", ("omega_L", "beta_b", "beta_l"))
    {0: 4.5}
    >>> claimed("start: 12/8 = 1.5; beta_b 3, beta_l 3", ("omega_L", "beta_b", "beta_l"))
    {0: 1.5, 1: 3.0, 2: 3.0}
    >>> claimed("unstable: 2*6000 = 12000, at most 10000", ("omega_L", "beta_b"))
    {0: 10000.0}
    """
    out: dict[int, float] = {}
    last: int | None = None
    patterns = [_name(n) for n in names]
    for piece in _SEGMENTS.split(text):
        clamp = _CLAMP.match(piece)
        if clamp and last is not None:
            out[last] = float(clamp[1])
            continue
        named = [(i, m) for i in range(1, len(names)) if (m := patterns[i].search(piece))]
        if named:
            i, m = named[-1]
            found = _LAST_NUM.findall(piece[m.end():])
        elif "=" in piece:
            i, found = 0, _LAST_NUM.findall(piece.rsplit("=", 1)[-1])
        else:
            continue
        if found:
            out[i], last = float(found[-1]), i
    return out


def mismatches(text: str, values: Sequence[float], last: Sequence[float] | None,
               names: Sequence[str]) -> list[str]:
    """The knobs of an answer that its written steps do not give, one sentence each.

    Parameters
    ----------
    text : str
        The answer's ``design`` text.
    values : sequence of float
        The answer's knobs, in the order of ``names``.
    last : sequence of float or None
        The knobs of the design before (the one an unnamed knob keeps), or None for a first design.
    names : sequence of str
        The agent's knob names; the first is the crossover.

    Returns
    -------
    list of str
        ``beta_b 480 where the steps give 48``; empty when every knob is accounted for.

    Examples
    --------
    >>> mismatches("PM short: beta_b 2*24 = 48", [480, 48], [480, 24], ("omega_L", "beta_b"))
    []
    >>> mismatches("fast: 12/2 = 6", [600, 2200], [700, 2200], ("omega_L", "beta_b"))
    ['omega_L 600 where the steps give 6']
    """
    if not isinstance(text, str):
        return []
    given = claimed(text, names)
    if last is not None and len(last) != len(values):
        last = None
    out = []
    for i, (name, v) in enumerate(zip(names, values)):
        want = given.get(i, last[i] if last is not None else None)
        if want is not None and not math.isclose(v, want, rel_tol=CLAIM_TOLERANCE, abs_tol=1e-12):
            out.append(f"{name} {v:g} where the steps give {want:g}")
    return out


def _span(text: str) -> tuple[float, float]:
    """The values that round to ``text`` at the digits it is written with."""
    x = abs(float(text))
    if x == 0 or not math.isfinite(x):
        return x, x
    e = math.floor(math.log10(x))
    unit = 10.0 ** (e - digits(text) + 1)
    below = unit / 10 if math.isclose(x, 10.0 ** e, rel_tol=1e-9) else unit  # 9.96 rounds up to 10
    return x - 0.5 * below, x + 0.5 * unit


def _same(x: str, y: str) -> bool:
    """Whether two written numbers can be roundings of one value (``10`` and ``15`` of 14.9983)."""
    (a, b), (c, d) = _span(x), _span(y)
    return a < d and c < b  # the spans overlap, not merely touch (120 and 130)


def ungrounded(text: str, prompt: str, constants: Sequence[float]) -> list[str]:
    """The operands of ``text``'s steps that come from nowhere, as written.

    An operand is grounded when it is one of ``constants``, a number of ``prompt`` (the
    user message: plant, window, memory) or a result written in ``text``: two numbers agree
    when one value rounds to both at the digits each is written with (``0.09`` is
    ``0.08994`` to one digit; ``0.1`` is not; ``10`` and ``15`` both round 14.9983).

    >>> ungrounded("between 3 and 4.5: 3+4.5 = 7.5; /2 = 3.8", "#1 [3, 3] slow\\n#2 [4.5, 3] fast", (2.0,))
    []
    >>> ungrounded("between 0.96 and 0.98: 0.96+0.98 = 1.9", "#4 [0.96, 3, 6] slow", (2.0,))
    ['0.98']
    """
    if not isinstance(text, str):
        return []
    pool = _SHOWN.findall(prompt) + _RESULT.findall(text)
    operands = [s for m in _OPERANDS.finditer(text) for s in (m[1], m[2])]
    operands += [m[2] for m in _CHAINED.finditer(text)]
    return [s for s in operands
            if float(s) not in constants and not any(_same(s, p) for p in pool)]


def wrong_way(text: str, omega: float, moves: Sequence[tuple[float, int]]) -> list[str]:
    """The crossover ``omega`` of an answer when it moves against the last measured design.

    ``moves`` are the measured designs' crossovers and the way each calls for, in the order
    measured (:func:`controlagent.agents.memory.crossover_moves`: +1 up, -1 down, 0 neither). A
    ``between`` step is left to :func:`controlagent.checks.brackets.false_brackets` (its rounded
    midpoint may land a hair outside a narrow bracket), a ``start`` step restarts, and a
    ``pole`` step (the PI zero on the slowest lag, :func:`controlagent.agents.rules.stepwise`)
    lowers a slow design's crossover when its phase margin is short.

    >>> wrong_way("fast: 4/2 = 2", 2.0, [(4.0, -1)]), wrong_way("slow: 2*4 = 8", 2.0, [(4.0, 1)])
    ([], ['omega_L 2 below 4, whose loop calls for a higher one'])
    >>> wrong_way("between 2 and 4: 2+4 = 6; /2 = 3", 5.0, [(2.0, 1), (4.0, -1)])
    []
    """
    if not moves or not math.isfinite(omega) or _NOT_JUDGED_WAY.search(text):
        return []
    w, way = moves[-1]
    if way == 0 or math.isclose(omega, w, rel_tol=CLAIM_TOLERANCE) or (omega - w) * way > 0:
        return []
    return [f"omega_L {omega:g} {'above' if way < 0 else 'below'} {w:g}, whose loop calls for a "
            f"{'lower' if way < 0 else 'higher'} one"]


def step_defects(text: str, values: Sequence[float], last: Sequence[float] | None, prompt: str,
                 names: Sequence[str], words: Collection[str], constants: Sequence[float],
                 moves: Sequence[tuple[float, int]] = ()) -> dict[str, list[str]]:
    """``mismatches``, ``ungrounded`` and ``wrong_way`` (only the non-empty ones) of a text
    in the steps of ``words``; nothing for prose; ``ungrounded`` only with a ``prompt``."""
    if not in_steps(text, set(words) | set(names)):
        return {}
    found = {"mismatches": mismatches(text, values, last, names),
             "ungrounded": ungrounded(text, prompt, constants) if prompt else [],
             "wrong_way": wrong_way(text, values[0], moves) if values else []}
    return {k: v for k, v in found.items() if v}
