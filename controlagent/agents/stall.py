"""When a design loop gives up before its budget: no progress, or every recent answer refused.

A loop that keeps failing the same way spends the rest of its budget for nothing (on
the builtin set, the few misses of the specialist spent nearly half of a run's time).
:class:`Stall` follows a loop's designs and says when to stop early:

* no stable design has improved on the best one for :data:`PATIENCE` designs in a row
  (a design improves when its settling-time plus phase-margin error, the ranking of
  :func:`controlagent.agents.memory.best_attempt`, falls by more than :data:`MIN_GAIN`);
* or the last :data:`REFUSED` iterations each had every answer asked again up to the
  limit (the model writes only what the checks refuse) without improving.

A loop that is still improving keeps its whole budget. The numbers were chosen on the
traces of the builtin set and of the tuning benchmark, replayed by
``bench/early_stop.py`` (``docs/design-loop.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

from controlagent.agents.memory import Attempt
from controlagent.control.requirements import Requirements, normalised_errors

#: Designs in a row without a better stable one after which a loop stops (0: never).
PATIENCE = 6
#: Iterations in a row resampled to the limit without a better design after which a loop stops (0: never).
REFUSED = 3
#: Relative fall of the error that counts as progress.
MIN_GAIN = 0.01


def error_score(attempt: Attempt, req: Requirements) -> float | None:
    """The ranking error of a stable measured design (lower is better), None for any other.

    >>> from controlagent.control.evaluator import measure
    >>> from controlagent.control.loopshape import loop_shaping
    >>> from controlagent.control.plant import parse_plant
    >>> g = parse_plant("5/(s+2)")
    >>> a = Attempt([4.5, 3.0], measure(g, loop_shaping(g, 4.5, 3.0)))
    >>> error_score(a, Requirements(60, 0.5, 3.0)), error_score(Attempt([]), Requirements(60, 0.5, 3.0))
    (0.0, None)
    """
    perf = attempt.performance
    if perf is None or not perf.stable:
        return None
    err = normalised_errors(perf, req)
    ts = err["settling_time_error"]
    return (ts if ts is not None else 1e9) + abs(err["phase_margin_error"])


@dataclass
class Stall:
    """How long a loop has gone without progress, and whether it should stop."""

    patience: int = PATIENCE
    refused_limit: int = REFUSED
    best: float | None = None
    since: int = 0
    refused: int = 0

    def add(self, attempt: Attempt, req: Requirements, exhausted: bool) -> None:
        """Take one iteration's measured attempt; ``exhausted``: its answers were resampled to the limit."""
        score = error_score(attempt, req)
        if score is not None and (self.best is None or score < self.best * (1 - MIN_GAIN)):
            self.best, self.since, self.refused = score, 0, 0
            return
        if score is not None and score < self.best:  # a little better: kept as the best, not as progress
            self.best = score
        self.since += 1
        self.refused = self.refused + 1 if exhausted else 0

    def reason(self) -> str | None:
        """Why the loop should stop now, or None to go on."""
        if self.patience and self.since >= self.patience:
            return f"no better design in the last {self.since} iterations"
        if self.refused_limit and self.refused >= self.refused_limit:
            return f"every answer of the last {self.refused} iterations was asked again to the limit"
        return None
