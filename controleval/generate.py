"""Seeded generator for the nine parametric ControlEval task types (``docs/controleval.md``).

``generate(seed)`` returns 50 tasks per type, reproducible bit for bit: every family draws
from its own child of ``numpy.random.SeedSequence(seed)`` in a fixed order, and every
number is rounded to six significant digits before anything is derived from it, so the
JSON text is the same on every machine. The hand-curated higher-order set is not made here.

Sampling (U = uniform). Where the paper's appendix text and its released sampling code
and data differ, the code and data win (``docs/controleval.md`` says why):

* first-order stable ``A/(s+B)``: ``A, B ~ U(0.1, 20)``, ``cT = 3/B``, PM ``U(45, 90)``;
  windows fast ``[U(0, .001cT), U(.3cT, .5cT)]``, moderate ``[U(.1cT, .5cT), U(cT, 5cT)]``,
  slow ``[U(5cT, 10cT), U(20cT, 30cT)]``. (The appendix text says ``K ~ U(0.005, 200)``
  and ``tau ~ U(0.05, 10)`` for ``K/(tau s + 1)``; its own code uses the ranges above.)
* second-order stable ``a/(s^2 + 2 zeta wn s + wn^2)``: ``zeta ~ U(.1, .99)``,
  ``wn ~ U(.1, 5)``, ``a ~ U(.1, 20)``, ``sT = 4/(zeta wn)``, PM ``U(45, 65)``; fast
  ``[U(0, .05sT), U(sT, 1.5sT)]`` (the appendix text says ``.005sT`` for the lower
  end), moderate ``[U(2sT, 2.5sT), U(3sT, 4sT)]``, slow ``[U(4sT, 5sT), U(6sT, 10sT)]``.
* first-order unstable ``A/(s-p)``: ``A ~ U(.1, 20)``, ``p ~ U(0, 20)``, ``cT = 3/p``,
  PM ``U(45, 90)``, window ``[U(0, .001cT), U(.3cT, .5cT)]``.
* second-order unstable: even ids ``a/(s^2 - 2 zeta wn s + wn^2)`` (ranges as the stable
  case, ``sT = 4/(zeta wn)``); odd ids ``A/((s+B)(s+C))``, ``A, B ~ U(.1, 20)``,
  ``C ~ U(-20, 0)``, ``sT = 3/min(B, |C|)``; PM ``U(45, 65)``, window
  ``[U(0, .05sT), U(sT, 1.5sT)]``.
* first-order with delay ``A exp(-theta s)/(s+B)``: ``A, B ~ U(.1, 20)``,
  ``theta ~ U(.1/B, .2/B)``, PM ``U(10, 45)``, window ``[U(4 theta, 5 theta),
  U(40 theta, 50 theta)]``, steady-state error ``1e-2``. (The appendix text gives PM
  ``U(45, 65)`` and the window in plant time constants; the released data is followed.)
* every task: ``gain_margin_min ~ U(5, 10)`` dB, ``overshoot_max ~ U(5, 20)`` %;
  steady-state error ``1e-4`` except the delay type. The three modes of a stable type
  share one plant and one set of margins.

Command line: ``python -m controleval.generate --seed 0 --out DIR`` writes the nine files.
"""

from __future__ import annotations

import argparse
from typing import Callable, Mapping

import numpy as np

from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements
from controleval.tasks import TASK_TYPES, Task, save_tasks

TASKS_PER_TYPE = 50
PARAMETRIC_TYPES: tuple[str, ...] = tuple(t for t in TASK_TYPES if t != "higher_order")
MODES = ("fast", "moderate", "slow")

#: Settling windows of the stable types as multiples of the time scale: (lo range, hi range).
FIRST_ORDER_WINDOWS = {"fast": ((0.0, 0.001), (0.3, 0.5)), "moderate": ((0.1, 0.5), (1.0, 5.0)),
                       "slow": ((5.0, 10.0), (20.0, 30.0))}
SECOND_ORDER_WINDOWS = {"fast": ((0.0, 0.05), (1.0, 1.5)), "moderate": ((2.0, 2.5), (3.0, 4.0)),
                        "slow": ((4.0, 5.0), (6.0, 10.0))}
UNSTABLE_WINDOW = ((0.0, 0.001), (0.3, 0.5))
SECOND_UNSTABLE_WINDOW = ((0.0, 0.05), (1.0, 1.5))
DELAY_WINDOW = ((4.0, 5.0), (40.0, 50.0))

_METADATA = {
    "first_order_stable": "First-order stable plant; the closed loop must settle {mode} relative to the plant's time constant.",
    "second_order_stable": "Second-order stable plant; the closed loop must settle {mode} relative to the plant's own decay.",
    "first_order_unstable": "First-order plant with one unstable pole; the loop must stabilise it and settle quickly.",
    "second_order_unstable": "Second-order plant with {count} unstable pole(s); the loop must stabilise it and settle quickly.",
    "first_order_w_delay": "First-order plant with an input delay; the loop must settle without pushing the bandwidth into the delay.",
}
_SPEED = {"fast": "fast", "moderate": "at a moderate pace", "slow": "slowly"}


def sig6(x: float) -> float:
    """Round to six significant digits, so the stored JSON text is short and stable."""
    return float(f"{x:.6g}")


class _Draw:
    """Uniform draws from one family's stream, each rounded to six significant digits."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def u(self, lo: float, hi: float) -> float:
        return sig6(float(self.rng.uniform(lo, hi)))

    def window(self, scale: float, spec: tuple[tuple[float, float], tuple[float, float]]) -> tuple[float, float]:
        (a, b), (c, d) = spec
        return self.u(a * scale, b * scale), self.u(c * scale, d * scale)

    def margins(self) -> tuple[float, float]:
        """(gain_margin_min dB, overshoot_max %), drawn for every task."""
        return self.u(5.0, 10.0), self.u(5.0, 20.0)


def _task(task_type: str, tid: int, plant: Plant, pm: float, window: tuple[float, float], sse: float,
          gm_os: tuple[float, float], metadata: str, scenario: str = "other") -> Task:
    req = Requirements(phase_margin_min=pm, settling_time_min=window[0], settling_time_max=window[1],
                       steadystate_error_max=sse)
    return Task(task_type, tid, plant, req, gm_os[0], gm_os[1], metadata, scenario)


def _by_speed(family: str, d: _Draw, n: int, windows: Mapping[str, tuple[float, float]],
              draw: Callable[[], tuple[Plant, float, float]]) -> dict[str, list[Task]]:
    """A stable family in its three speeds: ``draw()`` gives the plant, the PM floor and the time scale."""
    out: dict[str, list[Task]] = {f"{family}_{m}": [] for m in MODES}
    for i in range(n):
        plant, pm, scale = draw()
        gm_os = d.margins()
        for mode in MODES:
            text = _METADATA[family].format(mode=_SPEED[mode])
            out[f"{family}_{mode}"].append(
                _task(f"{family}_{mode}", i, plant, pm, d.window(scale, windows[mode]), 1e-4, gm_os, text, mode))
    return out


def _first_order_stable(d: _Draw, n: int) -> dict[str, list[Task]]:
    def draw() -> tuple[Plant, float, float]:
        a, b = d.u(0.1, 20.0), d.u(0.1, 20.0)
        return Plant.from_coeffs([a], [1.0, b]), d.u(45.0, 90.0), 3.0 / b

    return _by_speed("first_order_stable", d, n, FIRST_ORDER_WINDOWS, draw)


def _second_order_stable(d: _Draw, n: int) -> dict[str, list[Task]]:
    def draw() -> tuple[Plant, float, float]:
        zeta, wn, a = d.u(0.1, 0.99), d.u(0.1, 5.0), d.u(0.1, 20.0)
        den = [1.0, sig6(2 * zeta * wn), sig6(wn * wn)]
        return Plant.from_coeffs([a], den), d.u(45.0, 65.0), 8.0 / den[1]

    return _by_speed("second_order_stable", d, n, SECOND_ORDER_WINDOWS, draw)


def _first_order_unstable(d: _Draw, n: int) -> dict[str, list[Task]]:
    tasks = []
    for i in range(n):
        a, p = d.u(0.1, 20.0), d.u(0.0, 20.0)
        plant = Plant.from_coeffs([a], [1.0, -p])
        pm = d.u(45.0, 90.0)
        window = d.window(3.0 / max(p, 1e-12), UNSTABLE_WINDOW)
        tasks.append(_task("first_order_unstable", i, plant, pm, window, 1e-4, d.margins(),
                           _METADATA["first_order_unstable"]))
    return {"first_order_unstable": tasks}


def _second_order_unstable(d: _Draw, n: int) -> dict[str, list[Task]]:
    tasks = []
    for i in range(n):
        if i % 2 == 0:
            zeta, wn, a = d.u(0.1, 0.99), d.u(0.1, 5.0), d.u(0.1, 20.0)
            den = [1.0, sig6(-2 * zeta * wn), sig6(wn * wn)]
            st, count = 8.0 / abs(den[1]), 2
        else:
            a, b, c = d.u(0.1, 20.0), d.u(0.1, 20.0), d.u(-20.0, 0.0)
            den = [1.0, sig6(b + c), sig6(b * c)]
            st, count = 3.0 / max(min(b, abs(c)), 1e-12), 1
        plant = Plant.from_coeffs([a], den)
        pm = d.u(45.0, 65.0)
        window = d.window(st, SECOND_UNSTABLE_WINDOW)
        tasks.append(_task("second_order_unstable", i, plant, pm, window, 1e-4, d.margins(),
                           _METADATA["second_order_unstable"].format(count=count)))
    return {"second_order_unstable": tasks}


def _first_order_w_delay(d: _Draw, n: int) -> dict[str, list[Task]]:
    tasks = []
    for i in range(n):
        a, b = d.u(0.1, 20.0), d.u(0.1, 20.0)
        theta = d.u(0.1 / b, 0.2 / b)
        plant = Plant.from_coeffs([a], [1.0, b], theta)
        pm = d.u(10.0, 45.0)
        window = d.window(theta, DELAY_WINDOW)
        tasks.append(_task("first_order_w_delay", i, plant, pm, window, 1e-2, d.margins(),
                           _METADATA["first_order_w_delay"]))
    return {"first_order_w_delay": tasks}


#: Families in their fixed order; family k draws from child k of the seed.
FAMILIES: tuple[Callable[[_Draw, int], dict[str, list[Task]]], ...] = (
    _first_order_stable, _second_order_stable, _first_order_unstable, _second_order_unstable,
    _first_order_w_delay,
)


def generate(seed: int, n: int = TASKS_PER_TYPE) -> dict[str, list[Task]]:
    """``n`` tasks for each of the nine parametric types, reproducible from ``seed``.

    Each family has its own random stream, so changing ``n`` or one family's sampling
    leaves the others' tasks unchanged.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    children = np.random.SeedSequence(int(seed)).spawn(len(FAMILIES))
    out: dict[str, list[Task]] = {}
    for family, child in zip(FAMILIES, children):
        out.update(family(_Draw(np.random.default_rng(child)), n))
    return {t: out[t] for t in PARAMETRIC_TYPES}


def main(argv: list[str] | None = None) -> None:
    """Write the nine generated files of one seed into a directory."""
    ap = argparse.ArgumentParser(description="Generate the nine parametric ControlEval task files.")
    ap.add_argument("--seed", type=int, default=0, help="seed of every draw; the same seed gives the same files "
                    "bit for bit (default 0, the builtin fallback set)")
    ap.add_argument("--n", type=int, default=TASKS_PER_TYPE, help="tasks per type")
    ap.add_argument("--out", required=True, help="directory for the *_data.json files")
    args = ap.parse_args(argv)
    for path in save_tasks(generate(args.seed, args.n), args.out):
        print(path)


if __name__ == "__main__":
    main()
