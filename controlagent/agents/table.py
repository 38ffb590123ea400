"""The design table: candidate designs Python computes for the LLM at every iteration.

A small model cannot divide 3.9 by a settling time or size a lead from a phase deficit,
so the computation agent does that arithmetic up front: for each rule an engineer would
weigh now (a rule of thumb for the first crossover, or a move the last measurement asks
for) it sizes the knobs and lists them by rising ``omega_L``. The LLM's judgement is which
row fits the plant and the feedback, or numbers of its own; Python still measures
whatever it answers. The rules and sizing are the expert engineer's
(:func:`controlagent.agents.expert.candidates`), so the expert's answer is always a row.

>>> from controlagent.control.plant import parse_plant
>>> from controlagent.control.requirements import Requirements
>>> rows, pick = design_table(1, parse_plant("5/(s+2)"), Requirements(60, 0.5, 3.0), [])
>>> rows[pick].parameter
[2.407, 1.228]
"""

from __future__ import annotations

import string
from typing import Any, Sequence

from controlagent.agents import templates
from controlagent.agents.expert import Candidate, candidates
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements

__all__ = ["Candidate", "design_table", "label", "render_table"]


def design_table(agent: int, plant: Plant, req: Requirements, history: Sequence[Any],
                 budget: int | None = None) -> tuple[list[Candidate], int]:
    """The rows for this iteration, by rising omega_L, and which one the expert would take (``budget``: the loop's)."""
    return candidates(agent, plant, req, history, budget)


def label(i: int) -> str:
    """Row name: A, B, C, ..."""
    return string.ascii_uppercase[i % 26]


def render_table(rows: Sequence[Candidate], names: Sequence[str], compact: bool = False) -> str:
    """The table as the prompt shows it, one row per line under a header.

    The compact form drops the knob names and the phase aimed at, to keep prompts short.
    """
    lines = [templates.load(("compact/" if compact else "") + "table_header.txt")]
    for i, c in enumerate(rows):
        if compact:
            lines.append(f"{label(i)} [{', '.join(f'{v:.4g}' for v in c.parameter)}] {c.rule}")
        else:
            knobs = ", ".join(f"{n}={v:.4g}" for n, v in zip(names, c.parameter))
            lines.append(f"{label(i)}: [{knobs}] {c.rule}, PM aim {c.pm_aim:.0f} deg")
    return "\n".join(lines)
