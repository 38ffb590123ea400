"""The engineering suite: classic plants an engineer brings, outside the ten ControlEval types.

ControlEval's generators make first- and second-order lags, unstable poles and short
delays on one time scale. The suite adds what a control engineer meets every week, one
task type per family (``docs/controleval.md``):

* ``integrator`` (type 1), ``double_integrator`` (type 2), ``integrator_lags`` (an
  integrator behind two lags), ``unstable`` (unstable real poles and a levitation pair),
  ``nonminimum_phase`` (right-half-plane zeros), ``resonance`` (lightly damped modes),
  ``delay_lag`` and ``delay_two_lags`` (transport delays), and ``time_scale``
  (milliseconds to hours).

:data:`CURATED` holds the evaluation suite, written by hand with the requirements an
engineer would set; :func:`build_tasks` proves each feasible with a witness design of the
loop-shaping family (the expert, else a random search), and the shipped files
(``controleval/data/engineering/``) are what it writes. :func:`training_tasks` draws
random plants of the same families for fine-tuning, from training seeds only.

Command line: ``python -m controleval.engineering --out DIR`` writes the suite.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from controlagent.errors import ControlAgentError
from controlagent.control.plant import Plant, parse_plant
from controlagent.control.requirements import Requirements
from controleval.tasks import ENGINEERING_TYPES

if TYPE_CHECKING:
    from controleval.tasks import Task

#: The suite's task types (families), in report order.
FAMILIES: tuple[str, ...] = ENGINEERING_TYPES

#: Short column names for reports.
SHORT: dict[str, str] = {
    "integrator": "integrator", "double_integrator": "double int", "integrator_lags": "int + lags",
    "unstable": "unstable", "nonminimum_phase": "RHP zero", "resonance": "resonance",
    "delay_lag": "delay + lag", "delay_two_lags": "delay + 2 lags", "time_scale": "time scale",
}

# family -> [(plant, PM_min, Ts_min, Ts_max, what)]
CURATED: dict[str, list[tuple[str, float, float, float, str]]] = {
    "integrator": [
        ("8/(s(s+2))", 60, 1.0, 5.0, "DC motor position behind one lag"),
        ("0.02/s", 60, 30.0, 200.0, "tank level, a pure integrator"),
        ("100/(s(0.01s+1))", 55, 0.02, 0.15, "fast servo axis"),
        ("1.5/(s(5s+1))", 50, 10.0, 60.0, "slow positioning axis"),
        ("40/(s(s+20))", 65, 0.2, 1.0, "velocity-driven position loop"),
    ],
    "double_integrator": [
        ("1/s^2", 45, 2.0, 12.0, "satellite attitude, rigid body"),
        ("4/s^2", 50, 0.5, 4.0, "frictionless cart"),
        ("0.01/s^2", 45, 20.0, 150.0, "slow rigid body"),
        ("10/(s^2(0.05s+1))", 40, 1.0, 8.0, "double integrator with an actuator lag"),
        ("2/(s^2(0.2s+1))", 40, 3.0, 25.0, "rigid body with a slow actuator"),
    ],
    "integrator_lags": [
        ("1/(s(s+1)(0.5s+1))", 45, 4.0, 25.0, "integrator with two lags"),
        ("5/(s(0.2s+1)(0.05s+1))", 45, 1.0, 8.0, "motor position with electrical and mechanical lags"),
        ("0.1/(s(10s+1)(2s+1))", 45, 50.0, 300.0, "slow level loop with two lags"),
        ("50/(s(s+5)(s+10))", 45, 1.0, 6.0, "servo with two fast lags"),
        ("2/(s(s+1)^2)", 45, 5.0, 30.0, "integrator and a double lag"),
    ],
    "unstable": [
        ("3/(s-1)", 60, 0.2, 2.0, "one unstable pole"),
        ("1/(s^2-25)", 45, 0.2, 2.0, "magnetic levitation, poles at +-5 rad/s"),
        ("10/((s-2)(s+10))", 45, 0.3, 2.0, "linearised inverted pendulum"),
        ("0.05/(s-0.1)", 55, 5.0, 40.0, "slow thermal runaway"),
        ("20/((s-0.5)(s+4))", 50, 0.5, 4.0, "unstable pole below a stable lag"),
    ],
    "nonminimum_phase": [
        ("(1-0.5s)/((s+1)(2s+1))", 50, 5.0, 30.0, "boiler drum level, inverse response"),
        ("3*(1-0.2s)/(s+1)", 55, 1.0, 8.0, "first-order lag with a right-half-plane zero at 5 rad/s"),
        ("(1-2s)/((10s+1)(s+1))", 45, 20.0, 150.0, "slow process with inverse response"),
        ("5*(1-0.05s)/((0.5s+1)(0.1s+1))", 50, 0.5, 5.0, "fast right-half-plane zero at 20 rad/s"),
        ("(4-s)/(s^2+3s+4)", 50, 1.0, 10.0, "damped pair and a zero at 4 rad/s"),
    ],
    "resonance": [
        ("25/(s^2+0.5s+25)", 50, 1.0, 10.0, "lightly damped mode (zeta 0.05) at 5 rad/s"),
        ("100/(s^2+0.4s+100)", 45, 0.5, 6.0, "very lightly damped mode (zeta 0.02) at 10 rad/s"),
        ("4/((s+1)(s^2+0.2s+4))", 45, 5.0, 40.0, "lag and a mode at 2 rad/s (zeta 0.05)"),
        ("0.01/(s^2+0.02s+0.01)", 45, 50.0, 400.0, "slow mode (zeta 0.1) at 0.1 rad/s"),
        ("400/((s+10)(s^2+2s+400))", 45, 0.3, 4.0, "lag and a mode at 20 rad/s"),
    ],
    "delay_lag": [
        ("exp(-0.5s)/(2s+1)", 55, 2.0, 12.0, "delay a quarter of the lag"),
        ("2*exp(-30s)/(300s+1)", 50, 300.0, 1800.0, "thermal process, minutes"),
        ("0.8*exp(-1s)/(s+1)", 45, 4.0, 25.0, "delay equal to the time constant"),
        ("5*exp(-0.02s)/(0.5s+1)", 50, 0.2, 2.0, "small delay"),
        ("exp(-0.1s)/(10s+1)", 55, 1.0, 10.0, "small delay on a slow lag"),
    ],
    "delay_two_lags": [
        ("exp(-0.2s)/((s+1)(0.5s+1))", 45, 2.0, 12.0, "two lags and a delay"),
        ("exp(-2s)/((10s+1)(3s+1))", 45, 20.0, 120.0, "slow process with two lags"),
        ("3*exp(-0.05s)/((2s+1)(0.2s+1))", 50, 0.5, 5.0, "small delay, lags a decade apart"),
        ("exp(-5s)/((60s+1)(10s+1))", 45, 60.0, 400.0, "heat exchanger"),
        ("0.5*exp(-0.01s)/((0.1s+1)(0.02s+1))", 45, 0.05, 0.5, "fast lags and a small delay"),
    ],
    "time_scale": [
        ("0.5/(20s+1)", 60, 5.0, 40.0, "cruise control, vehicle speed"),
        ("1/(3600s+1)", 60, 600.0, 5000.0, "room temperature, an hour-long lag"),
        ("2000/(s+2000)", 60, 0.0005, 0.005, "motor current loop, milliseconds"),
        ("exp(-60s)/(1200s+1)", 50, 600.0, 4000.0, "furnace with a transport delay"),
        ("10000/(s^2+200s+10000)", 50, 0.02, 0.2, "fast actuator, a double pole at 100 rad/s"),
    ],
}


def curated() -> dict[str, list[tuple[Plant, Requirements, str]]]:
    """The suite as (plant, requirements, description) per family."""
    return {family: [(parse_plant(text), Requirements(pm, lo, hi, 1e-4), f"{text}: {what}")
                     for text, pm, lo, hi, what in entries]
            for family, entries in CURATED.items()}


def _margins(rng: np.random.Generator) -> tuple[float, float]:
    """(gain_margin_min dB, overshoot_max %) as every ControlEval task carries."""
    return float(f"{rng.uniform(5, 10):.6g}"), float(f"{rng.uniform(5, 20):.6g}")


def build_tasks(seed: int = 0, progress: Any = None) -> dict[str, list[Task]]:
    """The curated suite with a verified witness per task; a task without one is left out.

    ``progress`` (a text stream) gets a line per task, and one per task dropped.
    """
    from controleval.higher_order import find_witness
    from controleval.tasks import Task

    rng = np.random.default_rng(seed)
    out: dict[str, list[Task]] = {}
    for family, entries in curated().items():
        tasks = []
        for i, (plant, req, what) in enumerate(entries):
            witness = find_witness(plant, req, seed=seed + i, tries=3000)
            gm, os_ = _margins(rng)
            if progress is not None:
                print(f"{family} {i}: {what}: {'witness ' + str(witness) if witness else 'NO WITNESS, left out'}",
                      file=progress, flush=True)
            if witness is None:
                continue
            tasks.append(Task(family, i, plant, req, gm, os_, metadata=what, scenario="other",
                              witness=tuple(witness)))
        out[family] = tasks
    return out


# --------------------------------------------------------------------------- training tasks

TRAINING_SEED_MIN = 1000


def _lag(tau: float) -> list[float]:
    return [tau, 1.0]


def _poly(*factors: list[float]) -> list[float]:
    out = np.array([1.0])
    for f in factors:
        out = np.convolve(out, f)
    return out.tolist()


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _logu(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(10 ** rng.uniform(math.log10(lo), math.log10(hi)))


# Each draw returns (num, den, delay, what, T_ref): a plant in time constants near 1 s and
# the settling time around which its window is drawn. The time scale is applied afterwards.
Draw = Callable[[np.random.Generator], tuple[list[float], list[float], float, str, float]]


def _integrator(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    k = _logu(rng, 0.1, 10)
    if rng.random() < 0.25:
        return [k], [1.0, 0.0], 0.0, "pure integrator", _logu(rng, 2, 20) / k
    tau = _logu(rng, 0.1, 3)
    return [k], _poly([1.0, 0.0], _lag(tau)), 0.0, f"integrator and a lag of {tau:.3g} s", tau * _logu(rng, 4, 20)


def _double_integrator(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    k = _logu(rng, 0.1, 10)
    t = _logu(rng, 2, 15) / math.sqrt(k)
    if rng.random() < 0.5:
        return [k], [1.0, 0.0, 0.0], 0.0, "double integrator", t
    tau = t * _logu(rng, 0.01, 0.05)
    return [k], _poly([1.0, 0.0, 0.0], _lag(tau)), 0.0, f"double integrator and a lag of {tau:.3g} s", t


def _integrator_lags(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    t1, k = _logu(rng, 0.3, 3), _logu(rng, 0.1, 10)
    t2 = t1 * _logu(rng, 0.05, 1)
    return ([k], _poly([1.0, 0.0], _lag(t1), _lag(t2)), 0.0, f"integrator, lags of {t1:.3g} and {t2:.3g} s",
            (t1 + t2) * _logu(rng, 6, 25))


def _unstable(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    p, k = _logu(rng, 0.3, 3), _logu(rng, 0.3, 10)
    u = rng.random()
    if u < 0.35:
        return [k * p], [1.0, -p], 0.0, f"unstable pole at {p:.3g} rad/s", _logu(rng, 1.5, 5) / p
    if u < 0.7:
        q = p * _logu(rng, 2, 10)
        return [k * p * q], _poly([1.0, -p], [1.0, q]), 0.0, f"unstable pole at {p:.3g}, lag at {q:.3g} rad/s", \
            _logu(rng, 1.5, 5) / p
    return [k * p * p], [1.0, 0.0, -p * p], 0.0, f"levitation pair at +-{p:.3g} rad/s", _logu(rng, 1.5, 5) / p


def _nonminimum_phase(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    k, t1 = _logu(rng, 0.3, 10), _logu(rng, 0.3, 3)
    tz = t1 * _logu(rng, 0.05, 0.6)
    num = [-k * tz, k]
    if rng.random() < 0.35:
        den, what = _lag(t1), f"lag of {t1:.3g} s"
    else:
        t2 = t1 * _logu(rng, 0.1, 1)
        den, what = _poly(_lag(t1), _lag(t2)), f"lags of {t1:.3g} and {t2:.3g} s"
    return num, den, 0.0, f"right-half-plane zero at {1 / tz:.3g} rad/s, {what}", max(t1, 4 * tz) * _logu(rng, 2, 8)


def _resonance(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    wn, zeta, k = _logu(rng, 0.5, 5), _logu(rng, 0.01, 0.15), _logu(rng, 0.3, 10)
    pair = [1.0, 2 * zeta * wn, wn * wn]
    if rng.random() < 0.5:
        return [k * wn * wn], pair, 0.0, f"mode at {wn:.3g} rad/s, zeta {zeta:.2g}", _logu(rng, 2, 15) / (zeta * wn) ** 0.5 / wn ** 0.5
    tau = _logu(rng, 0.2, 3) / wn
    return ([k * wn * wn], _poly(_lag(tau), pair), 0.0, f"lag of {tau:.3g} s, mode at {wn:.3g} rad/s, zeta {zeta:.2g}",
            _logu(rng, 3, 20) * max(tau, 1 / wn))


def _delay_lag(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    tau, k = _logu(rng, 0.3, 3), _logu(rng, 0.2, 10)
    theta = tau * _logu(rng, 0.01, 1.0)
    return [k], _lag(tau), theta, f"lag of {tau:.3g} s, delay {theta:.3g} s", max(tau, 3 * theta) * _logu(rng, 1.5, 8)


def _delay_two_lags(rng: np.random.Generator) -> tuple[list[float], list[float], float, str, float]:
    t1, k = _logu(rng, 0.3, 3), _logu(rng, 0.2, 10)
    t2 = t1 * _logu(rng, 0.05, 1)
    theta = t1 * _logu(rng, 0.01, 0.5)
    return ([k], _poly(_lag(t1), _lag(t2)), theta, f"lags of {t1:.3g} and {t2:.3g} s, delay {theta:.3g} s",
            max(t1 + t2, 3 * theta) * _logu(rng, 1.5, 8))


DRAWS: dict[str, Draw] = {
    "integrator": _integrator, "double_integrator": _double_integrator, "integrator_lags": _integrator_lags,
    "unstable": _unstable, "nonminimum_phase": _nonminimum_phase, "resonance": _resonance,
    "delay_lag": _delay_lag, "delay_two_lags": _delay_two_lags,
}


def scaled(num: list[float], den: list[float], delay: float, scale: float) -> Plant:
    """``G(scale * s)``: every time constant and the delay multiplied by ``scale``, gains kept."""
    n = [c * scale ** (len(num) - 1 - i) for i, c in enumerate(num)]
    d = [c * scale ** (len(den) - 1 - i) for i, c in enumerate(den)]
    lead = next(c for c in d if c != 0)
    return Plant.from_coeffs([float(f"{c / lead:.6g}") for c in n], [float(f"{c / lead:.6g}") for c in d],
                             float(f"{delay * scale:.6g}"))


def training_tasks(seed: int, n: int = 20, families: tuple[str, ...] | None = None) -> dict[str, list[Task]]:
    """Random plants of the suite's families for fine-tuning data, each with a witness.

    Every plant is drawn near a 1 s time scale, then stretched by a factor log-uniform in
    [1e-3, 3e3] (``time_scale`` is not a family of its own here: every family spans it).
    PM_min is a whole number from U(40, 65); the window is ``[T/U(3, 8), T U(1.2, 2)]``
    around a settling time ``T`` drawn from the plant's own scale; a task is kept only
    when the expert (or a random search) finds a design meeting it, stored as ``witness``.
    Seeds below :data:`TRAINING_SEED_MIN` are refused: the curated suite is evaluation data.
    """
    from controleval.higher_order import find_witness
    from controleval.tasks import Task, task_key

    if seed < TRAINING_SEED_MIN:
        raise ValueError(f"training seeds start at {TRAINING_SEED_MIN} (got {seed})")
    chosen = families or tuple(DRAWS)
    unknown = [f for f in chosen if f not in DRAWS]
    if unknown:
        raise ValueError(f"unknown family {unknown[0]!r}; known: {', '.join(DRAWS)}")
    held = {task_key(t) for tasks in load_suite().values() for t in tasks}
    out: dict[str, list[Task]] = {}
    for k, family in enumerate(chosen):
        rng = np.random.default_rng([seed, k])
        tasks: list[Task] = []
        while len(tasks) < n:
            num, den, delay, what, t_ref = DRAWS[family](rng)
            scale = _logu(rng, 1e-3, 3e3) if rng.random() < 0.7 else 1.0
            pm = float(round(rng.uniform(40, 65)))
            t = t_ref * scale
            lo, hi = float(f"{t / rng.uniform(3, 8):.3g}"), float(f"{t * rng.uniform(1.2, 2):.3g}")
            gm, os_ = _margins(rng)
            try:
                plant = scaled(num, den, delay, scale)
                req = Requirements(pm, lo, hi, 1e-4)
            except (ControlAgentError, ValueError, ArithmeticError):  # a draw outside the input limits is redrawn
                continue
            witness = find_witness(plant, req, seed=int(rng.integers(2**31)), tries=200)
            if witness is None:
                continue
            task = Task(family, len(tasks), plant, req, gm, os_, scenario="other", witness=tuple(witness),
                        metadata=f"random training plant: {what}, time scale x{scale:.3g}")
            if task_key(task) not in held:
                tasks.append(task)
        out[family] = tasks
    return out


def load_suite() -> dict[str, list[Task]]:
    """The shipped suite (``controleval/data/engineering/``)."""
    from controleval.tasks import load_shipped

    return load_shipped("engineering", FAMILIES)


def main(argv: list[str] | None = None) -> None:
    """``python -m controleval.engineering --out DIR``: write the suite's files."""
    from controleval.tasks import write_suite

    write_suite(argv,
                "Write the engineering suite with a witness design per task.",
                build_tasks, 0, "seed of the witness searches and the margins")


if __name__ == "__main__":
    main()
