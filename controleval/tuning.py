"""The tuning benchmark: test processes of the PID-tuning literature, specs from SIMC.

Nine families (``docs/tuning.md``), each a task type of its own: lag chains with and
without delay, FOPDT and SOPDT over delay-to-lag ratios 0.01 to 10, integrating plants
with lags and delay, inverse-response lag chains, four spread lags, a lag with a lightly
damped mode from 0.2x to 20x its corner, and a double integrator (a conditionally
stable loop). Every plant is drawn from a seeded generator; its requirements come from
the SIMC design of :mod:`controleval.simc` measured by the evaluator: PM >= 45 deg and
a settling window ``[0.1 Ts, 1.5 Ts]`` around the SIMC loop's settling time ``Ts``. The
SIMC knobs are the task's witness, so every task is feasible in the family by
construction; a draw SIMC cannot design is drawn again.

:func:`build_tasks` (seed 0) writes the shipped set (``controleval/data/tuning/``);
:func:`training_tasks` draws the same families from training seeds only.

Command line: ``python -m controleval.tuning --out DIR`` writes the set.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from controlagent.errors import ControlAgentError
from controlagent.control.requirements import Requirements
from controleval.engineering import TRAINING_SEED_MIN, scaled
from controleval.tasks import TUNING_TYPES

if TYPE_CHECKING:
    from controleval.tasks import Task

#: The benchmark's families, in report order.
FAMILIES: tuple[str, ...] = TUNING_TYPES
#: Tasks per family in the shipped set.
PER_FAMILY = 6
#: The phase margin every task asks for (deg).
PM_MIN = 45.0
#: The settling window is ``[WINDOW[0] Ts, WINDOW[1] Ts]`` around SIMC's settling time.
WINDOW = (0.1, 1.5)
#: The seed of the shipped evaluation set.
EVAL_SEED = 0

#: A draw takes the generator and a quantile ``q`` in [0, 1) that places the family's main
#: parameter (delay ratio, order, zero, mode, spread) within its range; the set spreads
#: ``q`` over the range (one stratum per task), so every part of it is covered.
Draw = Callable[[np.random.Generator, float], tuple[list[float], list[float], float, str]]


def _logu(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(10 ** rng.uniform(math.log10(lo), math.log10(hi)))


def _logq(q: float, lo: float, hi: float) -> float:
    """The value a share ``q`` of the way from ``lo`` to ``hi`` on a log scale."""
    return float(10 ** (math.log10(lo) + q * (math.log10(hi) - math.log10(lo))))


def _intq(q: float, lo: int, hi: int) -> int:
    """A whole number in [lo, hi], a share ``q`` of the way."""
    return min(hi, lo + int(q * (hi - lo + 1)))


def _poly(*factors: list[float]) -> list[float]:
    out = np.array([1.0])
    for f in factors:
        out = np.convolve(out, f)
    return out.tolist()


def _chain(n: int) -> list[float]:
    return _poly(*[[1.0, 1.0]] * n)


def _lag_chain(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    n, k = _intq(q, 2, 8), _logu(rng, 0.5, 5)
    return [k], _chain(n), 0.0, f"lag chain (s+1)^-{n}"


def _lag_chain_delay(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    n, k, theta = _intq(q, 2, 8), _logu(rng, 0.5, 5), _logu(rng, 0.1, 5)
    return [k], _chain(n), theta, f"lag chain (s+1)^-{n}, delay {theta:.3g} s"


def _fopdt(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    k, ratio = _logu(rng, 0.5, 5), _logq(q, 0.01, 10)
    return [k], [1.0, 1.0], ratio, f"FOPDT, delay/lag {ratio:.3g}"


def _sopdt(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    k, ratio, t2 = _logu(rng, 0.5, 5), _logq(q, 0.01, 10), float(rng.uniform(0.1, 1.0))
    return [k], _poly([1.0, 1.0], [t2, 1.0]), ratio, f"SOPDT, lags 1 and {t2:.3g} s, delay/lag {ratio:.3g}"


def _integrating(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    m, k, theta = int(rng.integers(1, 3)), _logu(rng, 0.2, 5), _logq(q, 0.05, 2)
    return [k], _poly([1.0, 0.0], *[[1.0, 1.0]] * m), theta, f"integrator, {m} lag(s) of 1 s, delay {theta:.3g} s"


def _nmp_chain(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    n, a = int(rng.integers(2, 7)), 0.1 + 1.9 * q
    return [-a, 1.0], _chain(n), 0.0, f"(1 - {a:.3g}s)/(s+1)^{n}"


def _four_lags(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    alpha, k = _logq(q, 0.05, 0.7), _logu(rng, 0.5, 5)
    return [k], _poly(*[[alpha ** i, 1.0] for i in range(4)]), 0.0, f"four lags 1, a, a^2, a^3 with a = {alpha:.3g}"


def _lag_resonance(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    wn, zeta, k = _logq(q, 0.2, 20), float(rng.uniform(0.05, 0.3)), _logu(rng, 0.5, 5)
    pair = [1.0 / wn ** 2, 2 * zeta / wn, 1.0]
    return [k], _poly([1.0, 1.0], pair), 0.0, f"lag of 1 s and a mode at {wn:.3g}x its corner, zeta {zeta:.2g}"


def _conditionally_stable(rng: np.random.Generator, q: float) -> tuple[list[float], list[float], float, str]:
    k, tau, theta = _logu(rng, 0.2, 5), _logq(q, 0.05, 1), _logu(rng, 0.01, 0.5)
    return ([k], _poly([1.0, 0.0, 0.0], [tau, 1.0]), theta,
            f"double integrator, lag {tau:.3g} s, delay {theta:.3g} s (PID loop conditionally stable)")


DRAWS: dict[str, Draw] = dict(zip(FAMILIES, (
    _lag_chain, _lag_chain_delay, _fopdt, _sopdt, _integrating, _nmp_chain, _four_lags, _lag_resonance,
    _conditionally_stable)))


def _margins(rng: np.random.Generator) -> tuple[float, float]:
    """(gain_margin_min dB, overshoot_max %) as every ControlEval task carries."""
    return float(f"{rng.uniform(5, 10):.6g}"), float(f"{rng.uniform(5, 20):.6g}")


def draw_task(family: str, index: int, rng: np.random.Generator, stratum: tuple[int, int] = (0, 1),
              tries: int = 50) -> Task:
    """One task of a family: a random plant, SIMC's design as witness, the window around it.

    ``stratum`` ``(i, n)`` draws the family's main parameter from the i-th of n equal
    shares of its range. A draw SIMC cannot design (or whose time scale leaves the input
    limits) is redrawn in the same share, up to ``tries`` times.
    """
    from controleval.simc import design
    from controleval.tasks import Task

    last = ""
    for _ in range(tries):
        num, den, delay, what = DRAWS[family](rng, (stratum[0] + float(rng.random())) / stratum[1])
        scale = _logu(rng, 0.1, 10)
        gm, os_ = _margins(rng)
        try:
            plant = scaled(num, den, delay, scale)
            d = design(plant, PM_MIN)
            ts = float(d.performance.settling_time or math.nan)
            req = Requirements(PM_MIN, float(f"{WINDOW[0] * ts:.3g}"), float(f"{WINDOW[1] * ts:.3g}"), 1e-4)
        except (ControlAgentError, ValueError, ArithmeticError) as exc:
            last = str(exc)
            continue
        return Task(family, index, plant, req, gm, os_, scenario="other", witness=d.knobs,
                    metadata=f"{what}, time scale x{scale:.3g}; {d.note}, Ts {ts:.4g} s")
    raise ValueError(f"no {family} draw SIMC can design in {tries} tries ({last})")


def generate(seed: int, n: int = PER_FAMILY, families: tuple[str, ...] | None = None,
             progress: Any = None) -> dict[str, list[Task]]:
    """``n`` tasks per family, the same for the same seed (one stream per family), the
    i-th drawn from the i-th of ``n`` shares of the family's main range."""
    chosen = families or FAMILIES
    unknown = [f for f in chosen if f not in DRAWS]
    if unknown:
        raise ValueError(f"unknown family {unknown[0]!r}; known: {', '.join(DRAWS)}")
    out: dict[str, list[Task]] = {}
    for family in chosen:
        rng = np.random.default_rng([seed, FAMILIES.index(family), 27])
        out[family] = []
        for i in range(n):
            task = draw_task(family, i, rng, (i, n))
            if progress is not None:
                print(f"{family} {i}: {task.plant}: {task.requirements.describe()}", file=progress, flush=True)
            out[family].append(task)
    return out


def build_tasks(seed: int = EVAL_SEED, progress: Any = None) -> dict[str, list[Task]]:
    """The shipped evaluation set (:data:`PER_FAMILY` tasks per family)."""
    return generate(seed, PER_FAMILY, progress=progress)


def training_tasks(seed: int, n: int = 20, families: tuple[str, ...] | None = None) -> dict[str, list[Task]]:
    """Tasks of the same families for fine-tuning, never from an evaluation seed nor the shipped set.

    Seeds below :data:`TRAINING_SEED_MIN` are refused; a draw that poses a shipped task
    (same plant and requirements) is left out.
    """
    from controleval.tasks import task_key

    if seed < TRAINING_SEED_MIN:
        raise ValueError(f"training seeds start at {TRAINING_SEED_MIN} (got {seed})")
    held = {task_key(t) for tasks in load_suite().values() for t in tasks}
    return {family: [t for t in tasks if task_key(t) not in held]
            for family, tasks in generate(seed, n, families).items()}


def load_suite() -> dict[str, list[Task]]:
    """The shipped set (``controleval/data/tuning/``)."""
    from controleval.tasks import load_shipped

    return load_shipped("tuning", FAMILIES)


def main(argv: list[str] | None = None) -> None:
    """``python -m controleval.tuning --out DIR``: write the set's files."""
    from controleval.tasks import write_suite

    write_suite(argv,
                "Write the tuning benchmark with SIMC's design as each task's witness.",
                build_tasks, EVAL_SEED, "generator seed")


if __name__ == "__main__":
    main()
