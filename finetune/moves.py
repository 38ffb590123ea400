"""The kind of move a design answer makes, read from the labels of its written steps.

``finetune data --balance`` and ``--floor`` group training examples by it, so that the moves a
teacher makes rarely (a halving after an unstable loop around a stable plant, pure integral
action, a phase step by the crossover) are not drowned by its doublings.
"""

from __future__ import annotations

import json
import re
from typing import Any

from controlagent.agents.specs import AGENTS

__all__ = ["design_text", "move_kind"]


def design_text(parsed: Any) -> str:
    """The ``design`` text of a parsed answer ("" when it has none)."""
    return parsed.get("design", "") if isinstance(parsed, dict) else ""


# The knobs besides the crossover, by name (beta_b, beta_l), as the agents' specs list them.
_KNOBS_NAMED = re.compile(r"\b(" + "|".join(sorted({n for a in AGENTS.values() for n in a.knob_names[1:]})) + r")\b")
_LABEL_NUMBERS = re.compile(r"\s*\d.*$")
_DOUBLE, _HALVE = re.compile(r"(?<![\d.])2\*"), re.compile(r"/2(?![\d.])")


def move_kind(answer: str) -> str:
    """The kind of move an answer's steps make, from their labels and which way a crossover
    step goes: ``slow up``, ``unstable down``, ``between down``, ``PM short beta_b + slow up``,
    ``unstable twice pure integral``; ``other`` for prose.

    >>> move_kind('{"design": "PM short: beta_b 2*24 = 48; slow: 2*120 = 240", "parameter": [240, 48]}')
    'PM short beta_b + slow up'
    >>> move_kind('{"design": "PM short: 2*240 = 480", "parameter": [480, 96]}')
    'PM short omega_L up'
    >>> move_kind('{"design": "unstable: 3/2 = 1.5", "parameter": [1.5, 3, 3]}')
    'unstable down'
    """
    try:
        design = design_text(json.loads(answer))
    except (ValueError, TypeError):
        return "other"
    kinds = []
    for step in design.split(";"):
        label, _, body = step.partition(":") if ":" in step else ("", "", step)
        label = _LABEL_NUMBERS.sub("", label).strip()  # "between 2.4 and 4.8" is a "between"
        named = _KNOBS_NAMED.search(body)
        what = "pure integral" if "pure integral" in body else named[1] if named else (
            "omega_L" if "=" in body and label == "PM short" else "")
        way = "" if named or "=" not in body or label.startswith("start") else \
            "up" if _DOUBLE.search(body) else "down" if _HALVE.search(body) else ""
        kinds.append(" ".join(w for w in (label, what, way) if w))
    words = [k for k in kinds if k]
    return " + ".join(words) if words and len(" + ".join(words)) <= 80 else "other"
