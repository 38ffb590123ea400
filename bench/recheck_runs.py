"""Re-check every success of eval runs with an evaluator that shares no code with ours.

For each row a run marked successful, the final controller (from ``results.jsonl``) is
measured again on the task's plant:

* loops without delay through python-control: closed-loop poles of ``feedback(G K)``,
  the phase margin of ``margin(G K)``, and the 2% settling time read off
  ``step_response`` on a fine grid long enough for the slowest closed-loop pole;
* delayed loops by a fixed-step RK4 integration of the closed loop with the delay held
  in a buffer (step ``tau/400``), and the phase margin from the exact frequency response
  ``G(jw) K(jw) exp(-jw tau)`` on a dense grid with each crossover refined by bisection.

A *false accept* is a success whose re-measured figures miss a requirement by more than
the tolerance (0.1 deg of phase margin, 0.5% of the settling window's ends). The script
prints, per run, the successes checked and every disagreement.

Run: ``python bench/recheck_runs.py RUNDIR [RUNDIR ...]``
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import control as ct
import numpy as np
from scipy.signal import tf2ss

from controleval.runner import load_task_set, read_manifest, read_results

PM_TOL, TS_TOL = 0.1, 5e-3


def _settling(t: np.ndarray, y: np.ndarray) -> float | None:
    final = y[-1]
    outside = np.nonzero(np.abs(y - final) > 0.02 * abs(final))[0]
    if abs(final - 1.0) > 0.05:
        return None  # not tracking the step: no settling to speak of
    return float(t[outside[-1] + 1]) if outside.size and outside[-1] + 1 < t.size else 0.0


def _crossovers(resp, lo: float, hi: float) -> list[float]:
    w = np.logspace(math.log10(lo), math.log10(hi), 20000)
    mag = np.abs(resp(w)) - 1.0
    out = []
    for i in np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]:
        a, b = w[i], w[i + 1]
        for _ in range(60):
            m = math.sqrt(a * b)
            if np.sign(abs(resp(np.array([m]))[0]) - 1.0) == np.sign(mag[i]):
                a = m
            else:
                b = m
        out.append(math.sqrt(a * b))
    return out


def _phase_margin(num_l: np.ndarray, den_l: np.ndarray, delay: float) -> float:
    def resp(w: np.ndarray) -> np.ndarray:
        s = 1j * w
        return np.polyval(num_l, s) / np.polyval(den_l, s) * np.exp(-s * delay)

    cross = _crossovers(resp, 1e-7, 1e7)
    if not cross:
        return math.inf
    pms = [((math.degrees(np.angle(resp(np.array([w]))[0])) + 180.0 + 180.0) % 360.0) - 180.0 for w in cross]
    return min(pms, key=abs)


def _rk4_delayed(g, k, delay: float, t_end: float, steps_per_delay: int = 400) -> tuple[np.ndarray, np.ndarray]:
    ag, bg, cg, dg = (np.atleast_2d(x) for x in tf2ss(*g))
    ak, bk, ck, dk = (np.atleast_2d(x) for x in tf2ss(*k))
    h = delay / steps_per_delay
    n = int(math.ceil(t_end / h)) + 1
    xg, xk = np.zeros(ag.shape[0]), np.zeros(ak.shape[0])
    u_hist = np.zeros(n + steps_per_delay + 2)
    y = np.empty(n)

    def u_at(i: float) -> float:  # controller output i steps ago (linear between samples)
        j = int(math.floor(i))
        return u_hist[j] + (i - j) * (u_hist[min(j + 1, len(u_hist) - 1)] - u_hist[j])

    def deriv(xg, xk, ud):
        yy = (cg @ xg)[0] + dg[0, 0] * ud
        e = 1.0 - yy
        return ag @ xg + bg[:, 0] * ud, ak @ xk + bk[:, 0] * e

    for i in range(n):
        ud = u_at(i)
        y[i] = (cg @ xg)[0] + dg[0, 0] * ud
        u_hist[i + steps_per_delay] = (ck @ xk)[0] + dk[0, 0] * (1.0 - y[i])
        ud2, ud3 = u_at(i + 0.5), u_at(i + 1.0)
        k1g, k1k = deriv(xg, xk, ud)
        k2g, k2k = deriv(xg + h / 2 * k1g, xk + h / 2 * k1k, ud2)
        k3g, k3k = deriv(xg + h / 2 * k2g, xk + h / 2 * k2k, ud2)
        k4g, k4k = deriv(xg + h * k3g, xk + h * k3k, ud3)
        xg = xg + h / 6 * (k1g + 2 * k2g + 2 * k3g + k4g)
        xk = xk + h / 6 * (k1k + 2 * k2k + 2 * k3k + k4k)
    return np.arange(n) * h, y


def recheck(task, controller: dict) -> tuple[bool, str]:
    """(meets the requirements, the re-measured figures) for one task's final controller."""
    g, req = task.plant, task.requirements
    kn, kd = np.array(controller["num"], float), np.array(controller["den"], float)
    nl, dl = np.polymul(g.num, kn), np.polymul(g.den, kd)
    pm = _phase_margin(nl, dl, g.delay)
    hi = req.settling_time_max
    if g.delay == 0:
        loop = ct.tf(nl, dl)
        cl = ct.feedback(loop, 1)
        poles = ct.poles(cl)
        if np.any(poles.real >= 0):
            return False, "unstable (python-control)"
        slow = 1.0 / max(1e-12, float(np.min(-poles.real)))
        t = np.linspace(0.0, max(12 * hi, 14 * slow), 200001)
        t, y = ct.step_response(cl, t)
    else:
        t, y = _rk4_delayed((g.num, g.den), (kn, kd), g.delay, 12 * hi)
        if not np.all(np.isfinite(y)) or np.max(np.abs(y[len(y) // 2:])) > 10:
            return False, "diverges (RK4)"
    ts = _settling(np.asarray(t), np.asarray(y))
    ok = (ts is not None and pm >= req.phase_margin_min - PM_TOL
          and req.settling_time_min * (1 - TS_TOL) <= ts <= hi * (1 + TS_TOL))
    return ok, f"PM {pm:.3f} deg, Ts {ts if ts is None else f'{ts:.5g}'} s"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args(argv)
    total_bad = 0
    for run in args.runs:
        source = (read_manifest(run).get("tasks") or {}).get("source", "builtin")
        name = {"builtin:data": "builtin", "builtin:engineering": "engineering"}.get(source, source)
        tasks = {(t.type, t.id): t for ts in load_task_set(name).tasks.values() for t in ts}
        rows = [r for r in read_results(run).values() if r.success and r.controller]
        bad = []
        for r in rows:
            ok, what = recheck(tasks[(r.type, r.id)], r.controller)
            if not ok:
                bad.append(f"  {r.type}/{r.id}: ours {r.metrics.get('phase_margin')} deg, "
                           f"Ts {r.metrics.get('settling_time')} s; independent {what}")
        total_bad += len(bad)
        print(f"{run}: {len(rows)} successes re-checked, {len(bad)} false accept(s)")
        if bad:
            print("\n".join(bad))
    print(json.dumps({"false_accepts": total_bad}))
    return 1 if total_bad else 0


if __name__ == "__main__":
    sys.exit(main())
