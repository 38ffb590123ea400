"""Sweep random loops of the PID-tuning families and check every figure of the evaluator.

Families: lag chains of order 2 to 8, four spread lags, FOPDT/SOPDT with delay-to-lag
ratio 0.01 to 10, integrating plants with a lag and delay, non-minimum-phase chains
(1 - a s)/(s + 1)^n, lightly damped resonances (damping 0.001 to 0.3, 0.2x to 20x the lag
corner), closed loops with clustered or repeated poles, double integrators with delay;
each on a random time scale, under a SIMC-style PI (its gain and integral time spread
by a factor of two either way) or a lead. Every stable loop's settling time, overshoot
and phase margin are compared with references that share no code with the evaluator
(``tests/reference.py``: fixed-step RK4 with the delay in a buffer, exact
matrix-exponential samples, the exact L(jw) on a dense grid); tolerances as in
``tests/test_response.py``. Prints the disagreement count and every disagreement.

Run: ``python bench/evaluator_truth.py [--loops 10000] [--seed 0] [--workers 2]``
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from reference import expm_step, grid_figures, grid_phase_margin, rk4_batch  # noqa: E402

from controlagent.control.evaluator import measure  # noqa: E402
from controlagent.errors import ControlAgentError  # noqa: E402
from controlagent.control.loopshape import Controller  # noqa: E402
from controlagent.control.plant import Plant  # noqa: E402

FAMILIES = ("lag chain", "spread lags", "fopdt/sopdt", "integrating", "nonminimum phase", "resonance",
            "clustered poles", "double integrator")


def _chain(lags: list[float], zero: float = 0.0) -> tuple[list[float], list[float]]:
    den = np.array([1.0])
    for t in lags:
        den = np.convolve(den, [t, 1.0])
    num = np.array([-zero, 1.0]) if zero else np.array([1.0])
    return list(num / den[0]), list(den / den[0])


def _pi(t1: float, theta: float, gain: float, rng: np.random.Generator) -> Controller:
    theta = max(theta, 1e-3 * t1)
    kc = t1 / (gain * 2 * theta) * rng.uniform(0.5, 1.5)
    ti = min(t1, 8 * theta) * rng.uniform(0.7, 2.0)
    return Controller.from_coeffs([kc * ti, kc], [ti, 0])


def random_loop(rng: np.random.Generator, family: str) -> tuple[Plant, Controller]:
    """One loop of a family, on a random time scale."""
    scale = 10.0 ** rng.uniform(-2, 2)
    ratio = 10.0 ** rng.uniform(-2, 1)
    if family == "lag chain":
        n = int(rng.integers(2, 9))
        delay = ratio * scale if rng.random() < 0.8 else 0.0
        num, den = _chain([scale] * n)
        k = _pi(1.5 * scale, delay + (n - 1.5) * scale, 1.0, rng)
    elif family == "spread lags":
        lags = sorted((scale * 10.0 ** rng.uniform(-1.5, 0) for _ in range(4)), reverse=True)
        delay = ratio * scale
        num, den = _chain(lags)
        k = _pi(lags[0] + lags[1] / 2, delay + lags[1] / 2 + sum(lags[2:]), 1.0, rng)
    elif family == "fopdt/sopdt":
        lags = [scale] if rng.random() < 0.5 else [scale, scale * rng.uniform(0.05, 1)]
        delay = ratio * scale
        num, den = _chain(lags)
        k = _pi(lags[0] + (lags[1] / 2 if len(lags) > 1 else 0), delay + (lags[1] / 2 if len(lags) > 1 else 0), 1.0, rng)
    elif family == "integrating":
        lag, delay = scale * rng.uniform(0.05, 1), ratio * scale
        num, den = [1.0 / lag], [1.0, 1.0 / lag, 0.0]
        theta = delay + lag
        kc = 1 / (2 * theta) * rng.uniform(0.5, 1.5)
        ti = 8 * theta * rng.uniform(0.7, 2.0)
        k = Controller.from_coeffs([kc * ti, kc], [ti, 0])
    elif family == "nonminimum phase":
        n, a = int(rng.integers(2, 7)), rng.uniform(0.05, 2.0) * scale
        num, den = _chain([scale] * n, zero=a)
        delay = 0.0 if rng.random() < 0.5 else ratio * scale * 0.3
        k = _pi(1.5 * scale, a + delay + (n - 1.5) * scale, 1.0, rng)
    elif family == "resonance":
        zeta, wn = 10.0 ** rng.uniform(-3, math.log10(0.3)), rng.uniform(0.2, 20) / scale
        num = [wn * wn / scale]
        den = list(np.convolve([1, 1 / scale], [1, 2 * zeta * wn, wn * wn]))
        delay = 0.0 if rng.random() < 0.6 else ratio * scale * 0.1
        ki = zeta * rng.uniform(0.02, 0.5) / scale * (wn * scale if wn * scale < 1 else 1.0)
        k = Controller.from_coeffs([ki], [1, 0])
    elif family == "clustered poles":
        n, spread = int(rng.integers(2, 9)), rng.choice([0.0, 10.0 ** rng.uniform(-4, -2)])
        a = 10.0 ** rng.uniform(-10 / n, 10 / n)
        full = np.poly([-a * (1 + i * spread) for i in range(n)])
        d0 = float(full[-1])
        den = list(full)
        den[-1] = 0.0
        num, delay = [d0], 0.0
        k = Controller.from_coeffs([1.0], [1.0])
    else:  # double integrator with delay and a lead
        delay = scale
        wc = rng.uniform(0.05, 0.3) / delay
        z, p = wc / math.sqrt(10), wc * math.sqrt(10)
        num, den = [1.0], [1.0, 0.0, 0.0]
        k = Controller.from_coeffs([wc * wc * math.sqrt(10), wc * wc * math.sqrt(10) * z], [1, p])
    return Plant.from_coeffs(num, den, delay), k


def _speed(plant: Plant, k: Controller) -> float:
    roots = [abs(r) for p in (plant.den, k.den, plant.num, k.num) if len(p) > 1 for r in np.roots(p)]
    return max([r for r in roots if r > 0] or [1.0])


def _check(name: str, perf, t: np.ndarray, y: np.ndarray, pm_ref: float) -> list[str]:
    """Disagreements of one loop's figures with the references (empty when all agree)."""
    out = []
    final = 1.0 - perf.steadystate_error if perf.steadystate_error is not None else 1.0
    ref = grid_figures(t, y, final)
    if perf.settling_time is None:
        out.append(f"{name}: no settling time ({perf.unmeasured}); reference {ref['settling_time']}")
    elif ref["settling_time"] is None:
        out.append(f"{name}: reference did not settle by {t[-1]:.4g} s; ours {perf.settling_time:.6g}")
    else:
        sides = [ref["settling_time"], grid_figures(t, y, final, 0.021)["settling_time"],
                 grid_figures(t, y, final, 0.019)["settling_time"]]
        sides = [s for s in sides if s is not None]
        if not min(sides) * 0.99 <= perf.settling_time <= max(sides) * 1.01:
            out.append(f"{name}: Ts ours {perf.settling_time:.6g}, reference {ref['settling_time']:.6g}")
        if abs(perf.overshoot - ref["overshoot"]) > max(0.01 * ref["overshoot"], 0.05):
            out.append(f"{name}: overshoot ours {perf.overshoot:.5g}, reference {ref['overshoot']:.5g}")
    if not (math.isinf(pm_ref) and math.isinf(perf.phase_margin)) and abs(perf.phase_margin - pm_ref) > 0.1:
        out.append(f"{name}: PM ours {perf.phase_margin:.5g}, reference {pm_ref:.5g}")
    return out


def _pm_reference(plant: Plant, k: Controller) -> float:
    num, den = np.convolve(plant.num, k.num), np.convolve(plant.den, k.den)
    roots = [abs(r) for p in (num, den) if len(p) > 1 for r in np.roots(p) if abs(r) > 0]
    # down to 1e-8 of the slowest root: a slow integral action crosses over far below the plant
    lo, hi = min(roots + [1.0]) * 1e-8, max(roots + [1.0]) * 1e4
    if plant.delay:
        hi = max(hi, 1e2 / plant.delay)
    return grid_phase_margin(num, den, plant.delay, lo, hi, points=300_000)


def run_chunk(args: tuple[int, int, int]) -> dict:
    """Evaluate loops ``start .. start + count`` of the sweep and check the delay-free ones;
    the delayed ones come back for batched RK4 references (:func:`check_delayed`)."""
    seed, start, count = args
    warnings.filterwarnings("ignore")
    rows: list[str] = []
    delayed = []
    counts: Counter = Counter()
    eval_seconds = []
    for i in range(start, start + count):
        rng = np.random.default_rng([seed, i])
        family = FAMILIES[i % len(FAMILIES)]
        try:
            plant, k = random_loop(rng, family)
        except ControlAgentError:
            counts[f"{family}: refused by the input limits"] += 1
            continue
        t0 = time.perf_counter()
        try:
            perf = measure(plant, k)
        except ControlAgentError as exc:
            rows.append(f"#{i} {family}: evaluator refused: {exc}")
            continue
        eval_seconds.append(time.perf_counter() - t0)
        counts[f"{family}: {'stable' if perf.stable else 'unstable'}"] += 1
        if not perf.stable:
            continue
        ts = perf.settling_time or 100 * max(plant.delay, 1.0 / _speed(plant, k))
        horizon = 2.5 * ts + 4 * plant.delay
        name = f"#{i} {family} G={plant} K=({list(k.num)})/({list(k.den)})"
        if plant.delay:
            h_max = min(0.1 / _speed(plant, k), horizon / 4000)
            if horizon / h_max > 600_000:  # a stiff loop: RK4 stays accurate to h |p| = 0.25
                h_max = min(0.25 / _speed(plant, k), horizon / 4000)
            if horizon / h_max > 600_000:
                counts[f"{family}: stable"] -= 1
                counts[f"{family}: stable, reference too costly (over 600,000 RK4 steps), not checked"] += 1
                continue
            per = 1 << max(0, math.ceil(math.log2(plant.delay / h_max)))
            h = plant.delay / per
            delayed.append(((len(plant.den) - 1, len(k.den) - 1, per), name, plant, k, perf, h,
                            math.ceil(horizon / h)))
        else:
            speed = _speed(plant, k)
            num = np.convolve(plant.num, k.num)
            char = np.polyadd(np.convolve(plant.den, k.den), num)
            samples = int(min(400_000, max(20_001, horizon * speed * 20)))
            t, y = expm_step(num, char, horizon, samples)
            rows += _check(name, perf, t, y, _pm_reference(plant, k))
    return {"rows": rows, "counts": counts, "seconds": eval_seconds, "delayed": delayed}


def check_delayed(batch: list) -> list[str]:
    """One batch of delayed loops (same orders and steps per delay) against batched RK4."""
    warnings.filterwarnings("ignore")
    steps = max(r[6] for r in batch)
    ys = rk4_batch([(p.num, p.den, k.num, k.den) for _, _, p, k, _, _, _ in batch],
                   [r[5] for r in batch], batch[0][0][2], steps)
    rows = []
    for (_, name, plant, k, perf, h, n_steps), y in zip(batch, ys):
        rows += _check(name, perf, np.arange(n_steps + 1) * h, y[:n_steps + 1], _pm_reference(plant, k))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--loops", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    size = 100
    chunks = [(args.seed, s, min(size, args.loops - s)) for s in range(0, args.loops, size)]
    rows: list[str] = []
    counts: Counter = Counter()
    seconds: list[float] = []
    t0 = time.time()
    delayed: defaultdict = defaultdict(list)
    with ProcessPoolExecutor(args.workers) as pool:
        for done, out in enumerate(pool.map(run_chunk, chunks), 1):
            rows += out["rows"]
            counts.update(out["counts"])
            seconds += out["seconds"]
            for item in out["delayed"]:
                delayed[item[0]].append(item)
            print(f"  evaluated {min(done * size, args.loops)} / {args.loops} loops, {len(rows)} disagreements, "
                  f"{time.time() - t0:.0f} s", file=sys.stderr, flush=True)
        batches = []
        for items in delayed.values():
            items.sort(key=lambda r: r[6])
            batches += [items[j:j + 64] for j in range(0, len(items), 64)]
        for done, out in enumerate(pool.map(check_delayed, batches), 1):
            rows += out
            print(f"  delayed references: batch {done} / {len(batches)}, {len(rows)} disagreements, "
                  f"{time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    stable = sum(v for key, v in counts.items() if key.endswith(": stable"))
    skipped = sum(v for key, v in counts.items() if key.endswith("not checked"))
    print(f"loops: {args.loops} (seed {args.seed}); stable: {stable + skipped}, checked: {stable}")
    for key in sorted(counts):
        print(f"  {key}: {counts[key]}")
    print(f"evaluator per loop: median {np.median(seconds) * 1e3:.1f} ms, 90th percentile "
          f"{np.percentile(seconds, 90) * 1e3:.1f} ms, worst {max(seconds) * 1e3:.0f} ms")
    print(f"disagreements: {len(rows)}")
    for row in rows:
        print("  " + row)


if __name__ == "__main__":
    main()
