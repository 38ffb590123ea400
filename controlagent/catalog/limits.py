"""The limits on untrusted input, in one place (``docs/cli.md``, "Limits, errors and exit codes", lists them).

Every plant, controller, model answer, server reply and run size is checked against
these before any work starts, so that a hostile or merely mistaken input ends in a
clear error instead of a hang, a recursion overflow or a memory blow-up, and the
evaluator finishes in bounded time on everything it accepts.
"""

from __future__ import annotations

#: Characters of a plant description (expression, ``num=[..] den=[..]`` or JSON).
MAX_PLANT_TEXT = 10_000
#: Nesting depth of parentheses and signs in a plant expression.
MAX_NESTING = 64
#: Degree of a plant's (or a controller's) numerator and denominator.
MAX_DEGREE = 40
#: Largest magnitude of a coefficient, after the denominator is made monic.
MAX_COEFF = 1e12
#: Smallest magnitude of a nonzero coefficient, after the denominator is made monic.
MIN_COEFF = 1e-12
#: Longest plant delay in seconds.
MAX_DELAY = 1e3
#: Largest delay x bandwidth product, in turns of phase (``delay * w / 2 pi``) the
#: evaluator follows; a loop whose delay wraps the phase more often is refused.
MAX_DELAY_TURNS = 2_000
#: Highest Padé order of a delay (higher orders lose their poles to rounding in double precision).
MAX_PADE_ORDER = 8
#: Range of the loop-shaping crossover ``omega_L`` (rad/s) and the largest shape factor.
MIN_OMEGA, MAX_OMEGA = 1e-6, 1e6
MAX_BETA = 1e6
#: Iteration budget of one design.
MAX_ITERATIONS = 1_000
#: Characters of one model answer (longer answers are a failed iteration).
MAX_ANSWER_CHARS = 65_536
#: Bytes of one HTTP reply body.
MAX_REPLY_BYTES = 4 * 2**20
#: Token counts a server may report for one call.
MAX_TOKENS_REPORTED = 2**31 - 1
#: Largest ``max_tokens`` of one answer.
MAX_ANSWER_TOKENS = 32_768
#: ``eval run``: trials per task, (task, trial) jobs of one invocation, parallel workers.
MAX_TRIALS = 1_000
MAX_JOBS = 1_000_000
MAX_WORKERS = 64
