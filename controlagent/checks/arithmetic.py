"""The arithmetic a model writes in its ``design`` text, checked (``docs/protocols.md``).

In the paper protocol the model works out every knob itself and shows the steps
(``slow: 2*0.4 = 0.8``, ``between 1.6 and 3.2: 1.6+3.2 = 4.8; /2 = 2.4``). A small model
sometimes writes a step whose result is wrong (``1.6+3.2 = 5.8``). :func:`slips` finds
those steps so the loop can ask again; it never supplies the right number.

A result counts as right when it is the true value rounded to the digits it is written
with, never fewer than two significant ones: ``4.5+5 = 9.5`` and ``/2 = 4.8`` pass,
``4.5+5 = 9`` does not (nine is 9.5 to one digit).

>>> slips("between 1.6 and 3.2: 1.6+3.2 = 5.8; /2 = 2.9")
['1.6+3.2 = 5.8']
>>> slips("start: 12/30 = 0.4; beta_b 3, beta_l 3")
[]
>>> slips("between 4.5 and 5: 4.5+5 = 9; /2 = 4.5")
['4.5+5 = 9']
"""

from __future__ import annotations

import math
import operator
import re
from typing import Callable

__all__ = ["MIN_DIGITS", "digits", "slips"]

#: A written result is checked to at least this many significant digits.
MIN_DIGITS = 2

_NUM = r"(\d+(?:\.\d+)?)"
# "a op b = c", no operand cut out of a longer token ("x2*3", "1e-5/2 = 5e-6").
_BINARY = re.compile(r"(?<![\w.-])" + _NUM + r"\s*([-+*/])\s*" + _NUM + r"\s*=\s*" + _NUM + r"(?![\d.eE])")
# "= c; /2 = d": an operation on the result just written.
_CHAINED = re.compile(r"=\s*" + _NUM + r"\s*;\s*([*/])\s*" + _NUM + r"\s*=\s*" + _NUM + r"(?![\d.eE])")
_OPS: dict[str, Callable[[float, float], float]] = {
    "+": operator.add, "-": operator.sub, "*": operator.mul,
    "/": lambda a, b: a / b if b else math.inf,
}


def digits(text: str) -> int:
    """Significant digits a number is written with (an integer's trailing zeros do not count).

    >>> digits("0.090"), digits("130"), digits("4.75"), digits("1e-5")
    (2, 2, 3, 1)
    """
    mantissa = text.lower().split("e")[0]
    written = mantissa.replace(".", "").replace("-", "").lstrip("0")
    if "." not in mantissa:
        written = written.rstrip("0")
    return max(1, len(written))


def _wrong(a: float, op: str, b: float, written: str) -> bool:
    want, c = _OPS[op](a, b), float(written)
    if math.isclose(want, c, rel_tol=1e-9, abs_tol=1e-12):
        return False
    if not math.isfinite(want) or want == 0:
        return True
    unit = 10.0 ** (math.floor(math.log10(abs(want))) - max(MIN_DIGITS, digits(written)) + 1)
    return abs(c - want) > 0.5 * unit * (1 + 1e-9)


def slips(text: str) -> list[str]:
    """The written steps of ``text`` whose result is wrong, in the order they appear.

    Parameters
    ----------
    text : str
        A design explanation; anything that is not ``a op b = c`` (or ``= c; /2 = d``)
        is ignored, so prose and other notations never count as slips.

    Returns
    -------
    list of str
        The wrong steps as written; empty when every step checks out.

    Examples
    --------
    >>> slips("unstable: 0.015/2 = 0.00006; PM short: beta_l 2*3 = 6")
    ['0.015/2 = 0.00006']
    >>> slips("between 4.5 and 4.6: 4.5+4.6 = 9.1; /2 = 4.55")
    []
    >>> slips("between 0.96 and 1: 0.96+1 = 1.96; /2 = 0.05")
    ['= 1.96; /2 = 0.05']
    """
    if not isinstance(text, str):
        return []
    found = [m[0] for m in _BINARY.finditer(text)
             if _wrong(float(m[1]), m[2], float(m[3]), m[4])]
    found += [m[0] for m in _CHAINED.finditer(text)
              if _wrong(float(m[1]), m[2], float(m[3]), m[4])]
    return found
