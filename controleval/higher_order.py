"""The 50 hand-curated higher-order ControlEval tasks (25 stable, 25 unstable).

Each entry is a plant as an engineer writes it and the requirements we ask for. The
set mixes real poles, lightly damped pairs, fast parasitic poles, integrators, minimum-
and non-minimum-phase zeros, and one or two unstable poles. Every task is proven
feasible by a witness design in the loop-shaping family, found and re-verified by
:func:`find_witness`; tasks without one are not shipped.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from controlagent.agents.specs import BETA_B, BETA_L, OMEGA_L
from controlagent.control.evaluator import Performance, measure
from controlagent.errors import ControlAgentError
from controlagent.control.loopshape import loop_shaping
from controlagent.control.plant import Plant, parse_plant
from controlagent.control.requirements import Requirements, assess

if TYPE_CHECKING:
    from controleval.tasks import Task

# (plant, phase_margin_min, settling_time_min, settling_time_max, description)
STABLE: list[tuple[str, float, float, float, str]] = [
    ("225/(s^3+14.2s^2+46s+40)", 55, 0.3, 3.0, "three real poles, the paper's example"),
    ("50/((s+1)(s+5)(s+10))", 50, 0.5, 4.0, "three real poles a decade apart"),
    ("10/((s+0.5)(s+2)(s+4))", 55, 1.0, 8.0, "slow real poles"),
    ("100/((s+2)(s^2+2s+25))", 45, 0.5, 6.0, "real pole and a damped pair at 5 rad/s"),
    ("40/((s+1)(s^2+0.4s+16))", 45, 1.0, 10.0, "lightly damped pair (zeta 0.05) at 4 rad/s"),
    ("8/((s+1)^3)", 50, 2.0, 15.0, "triple pole"),
    ("1000/((s+10)(s+20)(s+50))", 50, 0.05, 0.6, "fast plant"),
    ("5*(s+2)/((s+1)(s+3)(s+5))", 55, 0.3, 3.0, "minimum-phase zero"),
    ("6*(1-0.5s)/((s+1)(s+2)(s+3))", 45, 2.0, 15.0, "right-half-plane zero at 2 rad/s"),
    ("20/((s+1)(s+2)(s+3)(s+4))", 45, 1.5, 12.0, "four real poles"),
    ("2/((s+0.2)(s+1)(s+5))", 55, 3.0, 30.0, "slow dominant pole"),
    ("30/((s+3)(s^2+s+9))", 45, 0.5, 6.0, "damped pair at 3 rad/s"),
    ("15*(s+1)/((s+0.5)(s+3)(s^2+2s+10))", 45, 0.5, 6.0, "zero and a damped pair, order four"),
    ("400/((s+2)(s+10)(s+40))", 50, 0.2, 2.0, "parasitic pole at 40 rad/s"),
    ("12/((s+2)(s^2+0.6s+9)(0.05s+1))", 45, 1.0, 12.0, "lightly damped pair plus a parasitic pole"),
    ("3*(s+4)/((s+1)(s+2)(s+6))", 60, 0.5, 4.0, "zero near the fast pole"),
    ("0.5/((s+0.1)(s+0.5)(s+2))", 50, 10.0, 80.0, "very slow plant"),
    ("80/((s+4)^2 (s+5))", 50, 0.3, 3.0, "double pole"),
    ("25/((s^2+2s+5)(s^2+4s+20))", 45, 0.5, 6.0, "two damped pairs"),
    ("9*(s^2+0.2s+4)/((s+1)(s+3)(s^2+0.5s+6))", 45, 0.5, 8.0, "lightly damped zeros near poles"),
    ("7/((s+1)(s+1.5)(s+2))", 55, 1.0, 10.0, "clustered poles"),
    ("60/((s+5)(s+6)(s+0.8))", 55, 0.5, 5.0, "one slow, two fast poles"),
    ("4*(2-s)/((s+2)(s+4)(s+1))", 45, 2.0, 20.0, "right-half-plane zero at 2 rad/s, order three"),
    ("200/((s+1)(s+10)(s+20)(s+30))", 45, 0.5, 5.0, "dominant pole and three fast ones"),
    ("18/((s+3)(s+0.6)(s^2+1.2s+36))", 45, 1.0, 12.0, "slow pole and a resonance at 6 rad/s"),
]

UNSTABLE: list[tuple[str, float, float, float, str]] = [
    ("10/((s-1)(s+2)(s+5))", 45, 0.2, 3.0, "one unstable real pole"),
    ("30/((s-2)(s+4)(s+10))", 45, 0.1, 2.0, "unstable pole at 2 rad/s"),
    ("5/((s-0.5)(s+1)(s+3))", 45, 0.5, 6.0, "slow unstable pole"),
    ("20/(s(s+2)(s+5))", 50, 0.5, 5.0, "integrator and two real poles"),
    ("4/(s(s+1)(s+4))", 50, 1.0, 10.0, "integrator, slow plant"),
    ("100/(s(s+5)(s+20))", 50, 0.2, 2.0, "integrator, fast plant"),
    ("20*(s+1)/((s-1)(s-2)(s+10))", 35, 0.3, 4.0, "two unstable real poles and a zero"),
    ("40/((s^2-0.4s+4)(s+8))", 40, 0.3, 4.0, "unstable pair at 2 rad/s"),
    ("15*(s+1)/((s-1)(s+3)(s+6))", 50, 0.2, 3.0, "unstable pole with a stabilising zero"),
    ("60/((s-3)(s+10)(s+15))", 45, 0.1, 1.5, "fast unstable pole"),
    ("8/(s^2 (s+4))", 40, 1.0, 12.0, "double integrator"),
    ("25*(s+0.5)/(s^2 (s+5))", 45, 0.5, 8.0, "double integrator with a zero"),
    ("12/((s-0.2)(s+1)(s+2)(s+6))", 45, 1.0, 15.0, "order four with a slow unstable pole"),
    ("80/((s-4)(s+8)(s+20))", 40, 0.1, 1.5, "unstable pole at 4 rad/s, fast plant"),
    ("6/(s(s^2+2s+4))", 45, 1.0, 12.0, "integrator and a damped pair"),
    ("9/((s-1)(s^2+3s+9))", 40, 0.5, 6.0, "unstable pole and a damped pair"),
    ("35/((s-0.8)(s+2)(s+7))", 45, 0.3, 4.0, "unstable pole below the plant's corners"),
    ("2*(s+2)/((s-1)(s-0.5)(s+4))", 40, 0.5, 8.0, "two unstable poles and a zero"),
    ("10/(s(s-1)(s+6))", 40, 0.3, 5.0, "integrator and an unstable pole"),
    ("45/((s-1.5)(s+3)(s+9))", 45, 0.2, 3.0, "unstable pole at 1.5 rad/s"),
    ("3/((s-0.3)(s+0.6)(s+3))", 45, 1.0, 15.0, "slow unstable plant"),
    ("150/((s-5)(s+15)(s+25))", 40, 0.05, 1.0, "very fast unstable pole"),
    ("18*(s+3)/((s-2)(s+1)(s+5)(s+9))", 45, 0.2, 3.0, "order four, unstable pole and a zero"),
    ("20*(s+1)/((s^2-s+2.5)(s+5))", 35, 0.3, 5.0, "unstable pair near 1.6 rad/s and a zero"),
    ("7/(s(s+0.5)(s+3))", 50, 2.0, 20.0, "integrator with a slow pole"),
]


def _search(plant: Plant, req: Requirements, rng: np.random.Generator, tries: int) -> list[float] | None:
    """Random search of the knobs (log-uniform) for a design meeting ``req``."""
    ts_mid = (req.settling_time_min + req.settling_time_max) / 2
    for _ in range(tries):
        knobs = [float(4 / ts_mid * 10 ** rng.uniform(-1, 1.3)), float(10 ** rng.uniform(-0.5, 2)),
                 float(10 ** rng.uniform(0, 2))]
        try:
            if assess(measure(plant, loop_shaping(plant, *knobs)), req).success:
                return [float(f"{v:.6g}") for v in knobs]
        except ControlAgentError:
            continue
    return None


def find_witness(plant: Plant, req: Requirements, seed: int = 0, tries: int = 4000) -> list[float] | None:
    """Knobs of a design that meets ``req``: the expert first, then a random search."""
    from controlagent.agents.loop import run_design
    from controlagent.agents.proposers import RuleProposer

    result = run_design(plant, req, RuleProposer("expert"))
    if result.success and result.best is not None:
        return list(result.best.parameter)
    return _search(plant, req, np.random.default_rng(seed), tries)


def fastest_design(plant: Plant, pm: float, seed: int = 0, tries: int = 3000) -> tuple[list[float], float] | None:
    """The quickest-settling design found by random search that is stable with PM >= pm."""
    rng = np.random.default_rng(seed)
    ts_guess = 4.0 / max(1e-3, float(np.max(np.abs(plant.poles))))
    best: tuple[list[float], float] | None = None
    for _ in range(tries):
        knobs = [float(f"{v:.6g}") for v in (4 / ts_guess * 10 ** rng.uniform(-2, 1.5),
                                               10 ** rng.uniform(-0.5, 2), 10 ** rng.uniform(0, 2))]
        try:
            perf = measure(plant, loop_shaping(plant, *knobs))
        except ControlAgentError:
            continue
        if perf.stable and perf.phase_margin >= pm and perf.settling_time is not None:
            if best is None or perf.settling_time < best[1]:
                best = (knobs, perf.settling_time)
    return best


def curate(seed: int = 0, progress: Any = None) -> list[tuple[Plant, Requirements, str, str, list[float]]]:
    """The 50 tasks with a witness each. A hand-set window that no design reaches is
    widened around the fastest design found (to 1.5x its settling time), and that
    widening is written into the task's description. ``progress`` (a text stream) gets
    one line per task."""
    out = []
    systems = curated()
    for i, (plant, req, scenario, what) in enumerate(systems):
        if progress is not None:
            print(f"[{i + 1}/{len(systems)}] {what}", file=progress, flush=True)
        witness = find_witness(plant, req, seed=seed + i, tries=1500)
        if witness is None:
            fast = fastest_design(plant, req.phase_margin_min + 1.0, seed=seed + i)
            if fast is None:
                continue
            knobs, ts = fast
            req = Requirements(req.phase_margin_min, min(req.settling_time_min, 0.2 * ts),
                               float(f"{max(req.settling_time_max, 1.5 * ts):.4g}"), req.steadystate_error_max)
            what += f" (window widened to {req.settling_time_max:g} s, the fastest found design settles in {ts:.3g} s)"
            witness = knobs if assess(measure(plant, loop_shaping(plant, *knobs)), req).success else None
            if witness is None:
                continue
        out.append((plant, req, scenario, what, witness))
    return out


def curated() -> list[tuple[Plant, Requirements, str, str]]:
    """The 50 entries as (plant, requirements, scenario, description), stable first."""
    out = []
    for group, scenario in ((STABLE, "stable"), (UNSTABLE, "unstable")):
        for text, pm, lo, hi, what in group:
            out.append((parse_plant(text), Requirements(pm, lo, hi, 1e-4), scenario, f"{text}: {what}"))
    return out


def build_tasks(seed: int = 0, progress: Any = None) -> list:
    """The curated set as :class:`controleval.tasks.Task` objects of type ``higher_order``.

    Like every ControlEval task they also carry ``gain_margin_min ~ U(5, 10)`` dB and
    ``overshoot_max ~ U(5, 20)`` %, drawn from ``seed``.
    """
    from controleval.tasks import Task

    rng = np.random.default_rng(seed)
    tasks = []
    for i, (plant, req, scenario, what, witness) in enumerate(curate(seed, progress)):
        tasks.append(Task("higher_order", i, plant, req, gain_margin_min=float(f"{rng.uniform(5, 10):.6g}"),
                          overshoot_max=float(f"{rng.uniform(5, 20):.6g}"), metadata=f"{scenario}: {what}", scenario="other",
                          witness=tuple(witness)))
    return tasks


# --------------------------------------------------------------------------- training tasks

#: Training seeds start here; seed 0 and the curated set above are the evaluation data.
TRAINING_SEED_MIN = 1000
_PLANT_DRAWS = 40  # plants drawn per task before giving up (a generator bug, not bad luck)
_SEARCH_TRIES = 120  # random designs measured per plant (none feasible: the plant is redrawn)
_REFINE_TRIES = 80  # local steps towards the target settling time
_TARGET_SPREAD = 10.0  # a witness settles within this factor of the target, else the plant is redrawn
_PM_SLACK = 0.5  # deg a witness keeps above PM_min, so rounding never decides feasibility


def _sig(x: float, digits: int = 6) -> float:
    """Round to ``digits`` significant digits (``+ 0.0`` turns ``-0.0`` into ``0.0``)."""
    return float(f"{x:.{digits}g}") + 0.0


def _draw_plant(rng: np.random.Generator, unstable: bool) -> tuple[Plant, str]:
    """One random plant of order 3 or 4 and a phrase saying what it is made of.

    Stable plants: real poles over 1-2 decades from a slowest corner ``w0``, often a damped
    pair (zeta 0.05-0.7) inside that spread, sometimes a minimum-phase zero or a right-half-
    plane zero 3-10x above the fastest pole. Unstable plants add an integrator, an
    unstable real pole or an unstable pair below the stable corners. ``|G(0)|`` (for an
    integrator ``|s G(s)|`` at 0) is ``10^U(0, 2)``; coefficients have six digits.
    """
    order = int(rng.integers(3, 5))
    w0 = 10 ** rng.uniform(-0.7, 1.0)
    span = rng.uniform(1.0, 2.0)
    kind = str(rng.choice(["integrator", "real", "pair"], p=[0.35, 0.4, 0.25])) if unstable else "none"
    slots = order - {"none": 0, "integrator": 1, "real": 1, "pair": 2}[kind]
    den = np.array([1.0, 0.0]) if kind == "integrator" else np.array([1.0])
    first = ["integrator"] if kind == "integrator" else []
    parts: list[str] = []
    pair_wn = 0.0
    if (slots >= 3 or (slots == 2 and rng.random() < 0.5)) and rng.random() < 0.5:
        pair_wn, zeta = w0 * 10 ** rng.uniform(0.0, span), rng.uniform(0.05, 0.7)
        den = np.convolve(den, [1.0, 2 * zeta * pair_wn, pair_wn**2])
        parts.append(f"damped pair (zeta {zeta:.2f}) at {pair_wn:.3g} rad/s")
        slots -= 2
    if slots > 0:  # the slowest at w0, the fastest at w0 10^span, the rest in between
        logs = [0.0] + ([span] if slots > 1 else []) + rng.uniform(0.0, span, max(0, slots - 2)).tolist()
        for x in sorted(logs):
            den = np.convolve(den, [1.0, w0 * 10**x])
        parts.insert(0, f"{slots} real poles from {w0:.3g} rad/s over {span:.2g} decades" if slots > 1
                     else f"real pole at {w0:.3g} rad/s")
    w_lo = w0 if slots > 0 else pair_wn
    w_hi = max(w0 * 10 ** span if slots > 1 else w0, pair_wn)
    if kind == "real":
        p = w_lo * 10 ** rng.uniform(-1.0, -0.15)
        den = np.convolve(den, [1.0, -p])
        first.append(f"unstable pole at {p:.3g} rad/s")
    elif kind == "pair":
        wn, zeta = w_lo * 10 ** rng.uniform(-1.0, -0.4), rng.uniform(0.05, 0.35)
        den = np.convolve(den, [1.0, -2 * zeta * wn, wn**2])
        first.append(f"unstable pair (zeta -{zeta:.2f}) at {wn:.3g} rad/s")
    num = np.array([1.0])
    u = rng.random()
    if not unstable and u < 0.15:
        z = w_hi * 10 ** rng.uniform(0.5, 1.0)
        num = np.array([-1.0 / z, 1.0])
        parts.append(f"right-half-plane zero at {z:.3g} rad/s")
    elif u > 0.7:
        z = w0 * 10 ** rng.uniform(-0.3, span)
        num = np.array([1.0 / z, 1.0])
        parts.append(f"minimum-phase zero at {z:.3g} rad/s")
    low = den[-2] if kind == "integrator" else den[-1]
    gain = 10 ** rng.uniform(0.0, 2.0) * abs(low)
    plant = Plant.from_coeffs([_sig(c) for c in gain * num], [_sig(c) for c in den])
    return plant, ", ".join(first + parts)


def _feasible(plant: Plant, knobs: list[float], pm: float) -> Performance | None:
    """The measured loop when it is stable, keeps ``PM >= pm + 0.5``, settles and has no error."""
    try:
        perf = measure(plant, loop_shaping(plant, *knobs))
    except ControlAgentError:
        return None
    ok = (perf.stable and perf.phase_margin >= pm + _PM_SLACK and perf.settling_time is not None
          and math.isfinite(perf.settling_time) and perf.settling_time > 0
          and perf.steadystate_error is not None and perf.steadystate_error <= 1e-6)
    return perf if ok else None


def _random_witness(plant: Plant, pm: float, rng: np.random.Generator) -> tuple[list[float], Performance] | None:
    """A feasible loop-shaping design settling near a time drawn from the plant's own scale.

    The target is ``T0 = c / w_slow`` with ``c`` log-uniform in [0.5, 5] and ``w_slow`` the
    slowest nonzero pole magnitude: where the curated windows sit. ``_SEARCH_TRIES`` log-uniform knob sets
    (crossover over the plant's corner frequencies) find feasible designs, and
    ``_REFINE_TRIES`` log-normal steps from the one settling nearest ``T0`` close in on
    it. None when no design is feasible or none settles within ``_TARGET_SPREAD`` of
    ``T0`` (a plant this family can only control far slower than its own poles).
    """
    poles = [abs(r) for r in plant.poles if abs(r) > 0]
    mags = poles + [abs(r) for r in plant.zeros if abs(r) > 0]
    lo, hi = math.log10(min(mags) / 10), math.log10(max(mags) * 3)
    target = math.log(10 ** rng.uniform(math.log10(0.5), math.log10(5.0)) / min(poles))

    def miss(kp: tuple[list[float], Performance]) -> float:
        return abs(math.log(kp[1].settling_time) - target)

    best: tuple[list[float], Performance] | None = None
    for _ in range(_SEARCH_TRIES):
        knobs = [_sig(10 ** rng.uniform(lo, hi)), _sig(10 ** rng.uniform(-0.5, 2)), _sig(10 ** rng.uniform(0, 2))]
        perf = _feasible(plant, knobs, pm)
        if perf is not None and (best is None or miss((knobs, perf)) < miss(best)):
            best = (knobs, perf)
    if best is None:
        return None
    for _ in range(_REFINE_TRIES):
        w, bb, bl = (k * 10 ** rng.normal(0.0, 0.15) for k in best[0])
        knobs = [_sig(min(w, OMEGA_L.high)), _sig(min(bb, BETA_B.high)), _sig(min(max(bl, BETA_L.low), BETA_L.high))]
        perf = _feasible(plant, knobs, pm)
        if perf is not None and miss((knobs, perf)) < miss(best):
            best = (knobs, perf)
    return best if miss(best) <= math.log(_TARGET_SPREAD) else None


def training_tasks(seed: int, n: int = 50) -> list[Task]:
    """Random higher-order tasks for fine-tuning data, each proven feasible by a witness.

    The curated 50 are the evaluation set; these come from a separate seed range so a
    student model is never trained on what it is scored on. Even ids are stable plants,
    odd ids unstable (integrator, unstable pole or pair), orders 3 and 4.

    Parameters
    ----------
    seed : int
        Training seed, ``>= 1000`` (:data:`TRAINING_SEED_MIN`); the same seed gives the
        same tasks on the same machine.
    n : int
        Number of tasks.

    Returns
    -------
    list of Task
        Type ``higher_order``, ids ``0..n-1``, scenario ``other``. ``PM_min`` is a whole
        number from U(40, 60); the settling window is ``[Ts*/U(2, 4), Ts* U(2, 4)]``
        around the settling time ``Ts*`` of the witness (a feasible loop-shaping design
        settling near a time drawn from the plant's own scale, stored as ``witness``);
        steady-state error <= 1e-4; gain margin and overshoot limits drawn as in
        :func:`build_tasks`. Plants without such a witness are redrawn.

    Raises
    ------
    ValueError
        For ``seed < 1000`` or ``n < 0``.
    """
    from controleval.tasks import Task

    if seed < TRAINING_SEED_MIN:
        raise ValueError(f"training seeds start at {TRAINING_SEED_MIN}; seed 0 and the curated set are the "
                         f"evaluation data (got seed {seed})")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    rng = np.random.default_rng(seed)
    curated_plants = {(p.num, p.den) for p, *_ in curated()}
    tasks = []
    for i in range(n):
        unstable = i % 2 == 1
        for _ in range(_PLANT_DRAWS):
            plant, what = _draw_plant(rng, unstable)
            pm = float(round(rng.uniform(40, 60)))
            search = np.random.default_rng(int(rng.integers(2**63)))
            if plant.is_stable == unstable or (plant.num, plant.den) in curated_plants:
                continue
            found = _random_witness(plant, pm, search)
            if found is None:
                continue
            knobs, perf = found
            ts = perf.settling_time
            req = Requirements(pm, _sig(ts / rng.uniform(2, 4), 3), _sig(ts * rng.uniform(2, 4), 3), 1e-4)
            if assess(measure(plant, loop_shaping(plant, *knobs)), req).success:
                break
        else:
            raise RuntimeError(f"no feasible plant in {_PLANT_DRAWS} draws for training task {i} (seed {seed})")
        group = "unstable" if unstable else "stable"
        tasks.append(Task("higher_order", i, plant, req, gain_margin_min=_sig(rng.uniform(5, 10)),
                          overshoot_max=_sig(rng.uniform(5, 20)),
                          metadata=f"{group}: {plant}: random training plant ({what}); witness settles in {ts:.3g} s",
                          scenario="other", witness=tuple(knobs)))
    return tasks


def main(argv: list[str] | None = None) -> None:
    """``python -m controleval.higher_order --out DIR``: write higher_order_data.json."""
    import argparse
    import sys

    from controleval.tasks import save_tasks

    ap = argparse.ArgumentParser(description="Write the curated higher-order ControlEval tasks with witnesses "
                                 "(about a minute: each task's witness design is searched for).")
    ap.add_argument("--out", required=True, help="directory for higher_order_data.json")
    ap.add_argument("--seed", type=int, default=0, help="seed of the witness searches and of gain_margin_min / "
                    "overshoot_max (default 0, the shipped set)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = ap.parse_args(argv)
    tasks = build_tasks(args.seed, None if args.quiet else sys.stderr)
    save_tasks({"higher_order": tasks}, args.out)
    print(f"wrote {len(tasks)} higher-order tasks to {args.out}")


if __name__ == "__main__":
    main()
