"""Our evaluator vs the straightforward python-control pipeline on the same designs.

For a few hundred random designs (ControlEval-like plants of all six classes, knobs
around sensible values) it times :func:`controlagent.control.evaluator.measure` and the
pipeline ``margin + feedback + poles + step_info`` (delays through a Padé-5 model, since
python-control has no exact delay), prints the per-design medians and their ratio, and
lists every success-verdict disagreement with its cause. Each disagreement is settled by
an independent reference (a tight adaptive ODE solve of the closed loop, and for delays
the exact delayed simulation), so the script also counts wrong verdicts of ours.

Run: ``python bench/evaluator_speed.py [--designs 300] [--seed 0]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

import control as ct
import numpy as np
from scipy.integrate import solve_ivp
from scipy.signal import tf2ss

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from reference import grid_figures, rk4_step  # noqa: E402

from controlagent.control.evaluator import measure, pade  # noqa: E402
from controlagent.agents.specs import LEAD_AGENTS  # noqa: E402
from controlagent.control.loopshape import loop_shaping  # noqa: E402
from controlagent.control.plant import Plant  # noqa: E402
from controlagent.control.requirements import Requirements, assess  # noqa: E402


def random_design(rng: np.random.Generator) -> tuple[Plant, float, float, float | None, Requirements]:
    """A ControlEval-like plant, requirements, and knobs an agent might propose."""
    kind = rng.integers(6)
    if kind == 0:
        b = rng.uniform(0.1, 20)
        plant, scale = Plant.from_coeffs([rng.uniform(0.1, 20)], [1, b]), 3 / b
    elif kind == 1:
        p = rng.uniform(0.1, 20)
        plant, scale = Plant.from_coeffs([rng.uniform(0.1, 20)], [1, -p]), 3 / p
    elif kind == 2:
        z, wn = rng.uniform(0.1, 0.99), rng.uniform(0.1, 5)
        plant, scale = Plant.from_coeffs([rng.uniform(0.1, 20)], [1, 2 * z * wn, wn * wn]), 4 / (z * wn)
    elif kind == 3:
        b, c = rng.uniform(0.1, 20), rng.uniform(-20, -0.1)
        plant, scale = Plant.from_coeffs([rng.uniform(0.1, 20)], np.convolve([1, b], [1, c])), 3 / min(b, -c)
    elif kind == 4:
        b = rng.uniform(0.1, 10)
        tau = rng.uniform(0.1, 0.2) / b
        plant, scale = Plant.from_coeffs([rng.uniform(0.1, 20)], [1, b], tau), 20 * tau
    else:
        poles = -rng.uniform(0.2, 10, 3)
        if rng.random() < 0.4:
            poles[0] = rng.uniform(0.1, 2)
        plant, scale = Plant.from_coeffs([rng.uniform(1, 50) * np.prod(np.abs(poles))], np.poly(poles)), 4.0
    ts_max = scale * rng.uniform(0.5, 3)
    req = Requirements(rng.uniform(40, 70), ts_max * rng.uniform(0, 0.3), ts_max, 1e-2)
    wl = float(4 / ts_max * 10 ** rng.uniform(-0.5, 0.8))
    if kind in (1, 3) or (kind == 5 and np.any(plant.poles.real > 0)):
        wl = max(wl, 2.5 * float(max(plant.poles.real)) * rng.uniform(0.8, 2))
    if plant.delay:
        wl = min(wl, rng.uniform(0.3, 1.2) * math.pi / (4 * plant.delay))
    bl = float(rng.uniform(1.5, 8)) if plant.agent in LEAD_AGENTS else None
    return plant, wl, float(10 ** rng.uniform(-0.5, 1)), bl, req


def python_control_pipeline(plant: Plant, num, den, req: Requirements) -> tuple[bool, dict]:
    """The naive verdict: margin + feedback + poles + step_info (Padé-5 for a delay)."""
    G = ct.tf(plant.num, plant.den)
    if plant.delay:
        G = G * ct.tf(*pade(plant.delay, 5))
    L = G * ct.tf(num, den)
    gm, pm, wpc, wgc = ct.margin(L)
    T = ct.feedback(L)
    stable = bool(np.all(T.poles().real < 0))
    try:
        ts = ct.step_info(T)["SettlingTime"]
    except (IndexError, ValueError):  # python-control crashes on some unstable responses
        ts = float("nan")
    sse = abs(1 - float(ct.dcgain(T)))
    ok = stable and pm >= req.phase_margin_min and req.settling_time_min <= ts <= req.settling_time_max \
        and sse <= req.steadystate_error_max
    return ok, {"stable": stable, "pm": pm, "ts": ts}


def reference_ts(plant: Plant, k, t_end: float) -> float:
    """Independent settling time: tight ODE solve (rational) or exact delayed simulation."""
    if plant.delay:
        t, y = rk4_step(plant.num, plant.den, k.num, k.den, plant.delay, t_end, plant.delay / 200)
        return grid_figures(t, y, 1.0)["settling_time"] or math.inf
    T = ct.feedback(ct.tf(plant.num, plant.den) * ct.tf(k.num, k.den))
    n, d = T.num[0][0], T.den[0][0]
    a, b, c, dd = tf2ss(n, d)
    sol = solve_ivp(lambda _, x: a @ x + b[:, 0], (0, t_end), np.zeros(a.shape[0]), method="DOP853",
                    rtol=1e-11, atol=1e-13, dense_output=True)
    t = np.linspace(0, t_end, 400_001)
    ts = grid_figures(t, (c @ sol.sol(t))[0] + dd[0, 0], float(np.polyval(n, 0) / np.polyval(d, 0)))["settling_time"]
    return math.inf if ts is None else ts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--designs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    rng = np.random.default_rng(args.seed)
    designs = [random_design(rng) for _ in range(args.designs)]
    ours_t, ct_t, disagreements, wrong_ours, successes = [], [], [], 0, 0
    for plant, wl, bb, bl, req in designs:
        k = loop_shaping(plant, wl, bb, bl)
        t0 = time.perf_counter()
        perf = measure(plant, k)
        ok_ours = assess(perf, req).success
        ours_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ok_ct, info = python_control_pipeline(plant, k.num, k.den, req)
        ct_t.append(time.perf_counter() - t0)
        successes += ok_ours
        if ok_ours == ok_ct:
            continue
        if perf.stable != info["stable"]:
            why = f"stability: ours {perf.stable}, python-control {info['stable']} (Padé-5 vs exact delay)"
            truth_ts = None
        elif abs(perf.phase_margin - info["pm"]) > 0.01:
            why = f"phase margin: ours {perf.phase_margin:.3f}, python-control {info['pm']:.3f} (exact vs Padé delay)"
            truth_ts = None
        else:
            truth_ts = reference_ts(plant, k, 6 * max(perf.settling_time or 1.0, req.settling_time_max))
            why = f"settling time: ours {perf.settling_time:.5g}, python-control {info['ts']:.5g}, reference {truth_ts:.5g}"
            if not math.isfinite(info["ts"]):
                why += " (python-control horizon too short: NaN)"
        if truth_ts is not None:
            truth_ok = perf.stable and req.settling_time_min <= truth_ts <= req.settling_time_max \
                and perf.phase_margin >= req.phase_margin_min
            wrong_ours += truth_ok != ok_ours
        disagreements.append(f"  agent {plant.agent}: ours {'pass' if ok_ours else 'fail'}, "
                             f"python-control {'pass' if ok_ct else 'fail'} -- {why}")
    mo, mc = statistics.median(ours_t) * 1e3, statistics.median(ct_t) * 1e3
    delayed = [t for t, (plant, *_) in zip(ours_t, designs) if plant.delay]
    print(f"designs evaluated: {len(designs)} (successes by our verdict: {successes})")
    print(f"ours per design: median {mo:.3f} ms, 90th percentile {np.percentile(ours_t, 90) * 1e3:.3f} ms; "
          f"delayed designs ({len(delayed)}): median {statistics.median(delayed) * 1e3:.3f} ms")
    print(f"median per design: ours {mo:.3f} ms, python-control pipeline {mc:.3f} ms, ratio {mc / mo:.1f}x")
    print(f"verdict disagreements: {len(disagreements)}; wrong verdicts of ours (vs independent reference): {wrong_ours}")
    for line in disagreements:
        print(line)


if __name__ == "__main__":
    main()
