"""A bracket a model writes in its ``design`` text, checked against the measured designs.

In the paper protocol the model narrows the crossover by bisection once a slow and a
fast design stand on either side of the settling window
(``between 1.6 and 3.2: 1.6+3.2 = 4.8; /2 = 2.4``). A small model sometimes names a
bracket the memory contradicts:

* both ends on one side (``between 4.5 and 5`` when both were fast), or the same end twice;
  a slow end must be the lower one, a fast end the upper;
* a wider bracket than the memory holds (a measured slow or fast design lies between its ends).

:func:`false_brackets` finds those claims so the loop can ask again; it never names
the right bracket. Only ends that are measured crossovers are checked: prose such as
``PM between 45 and 60`` names no measured design and is ignored.

>>> false_brackets("between 4.5 and 5: 4.5+5 = 9.5; /2 = 4.8", [(3.0, 1), (4.5, -1), (5.0, -1)])
['between 4.5 and 5']
>>> false_brackets("between 3 and 4.5: 3+4.5 = 7.5; /2 = 3.8", [(3.0, 1), (4.5, -1), (5.0, -1)])
[]
"""

from __future__ import annotations

import math
import re
from typing import Sequence

__all__ = ["MATCH_TOLERANCE", "false_brackets"]

#: Relative distance within which a written end names a measured crossover (two digits written).
MATCH_TOLERANCE = 0.01

_NUM = r"(\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)"
_BETWEEN = re.compile(r"between\s+" + _NUM + r"\s+and\s+" + _NUM + r"(?![\d.])", re.IGNORECASE)


def _direction(w: float, measured: Sequence[tuple[float, int]]) -> int | None:
    """The move the measured design(s) at crossover ``w`` call for, or None (unmeasured, or mixed)."""
    found = {d for x, d in measured if math.isclose(x, w, rel_tol=MATCH_TOLERANCE)}
    return found.pop() if len(found) == 1 else None


def false_brackets(text: str, measured: Sequence[tuple[float, int]]) -> list[str]:
    """The ``between a and b`` claims of ``text`` that the measured designs contradict.

    Parameters
    ----------
    text : str
        A design explanation.
    measured : sequence of (float, int)
        Each measured design's crossover ``omega_L`` and the move its settling time calls
        for: +1 raise ``omega_L`` (too slow), -1 lower it (too fast), 0 neither
        (:func:`controlagent.agents.memory.direction`).

    Returns
    -------
    list of str
        The false claims as written (``between 4.5 and 5``); empty when none.

    Examples
    --------
    >>> memory = [(0.6, 1), (0.8, -1), (0.96, -1)]
    >>> false_brackets("between 0.6 and 0.96: 0.6+0.96 = 1.6; /2 = 0.8", memory)
    ['between 0.6 and 0.96']
    >>> false_brackets("between 0.8 and 0.8: 0.8+0.8 = 1.6; /2 = 0.8", memory)
    ['between 0.8 and 0.8']
    >>> false_brackets("PM between 45 and 60 deg", memory)
    []
    """
    if not isinstance(text, str):
        return []
    found = []
    for m in _BETWEEN.finditer(text):
        a, b = float(m[1]), float(m[2])
        if not (math.isfinite(a) and math.isfinite(b)):
            continue
        lo, hi = min(a, b), max(a, b)
        ends = (_direction(lo, measured), _direction(hi, measured))
        if math.isclose(lo, hi, rel_tol=MATCH_TOLERANCE) and ends[0] is not None:
            found.append(m[0])  # the same measured design at both ends
            continue
        if None in ends or 0 in ends:
            continue  # an end that names no measured design, or one in the window: no claim to check
        if ends != (1, -1):
            found.append(m[0])
            continue
        inside = [x for x, d in measured if d != 0 and lo < x < hi
                  and not math.isclose(x, lo, rel_tol=MATCH_TOLERANCE)
                  and not math.isclose(x, hi, rel_tol=MATCH_TOLERANCE)]
        if inside:
            found.append(m[0])
    return found
