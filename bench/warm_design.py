"""Warm designs: consecutive ``ca.design(..., protocol="paper")`` calls in one process.

The first call loads the embedded model (SmolLM2-135M with the paper specialist); the
later ones reuse it from ``ca.design``'s cache. Prints the load time once, then for each
call its wall seconds, iterations and wall seconds per iteration, and the median per
iteration of calls 2 to N (the issue's target: at most 3 s on a quiet machine). It also
prints the 1-minute load average before and after, since a busy machine slows every
number here.

Run: ``python bench/warm_design.py [--backend llamacpp] [--max-iter N] [--threads N]``. It
writes nothing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import controlagent as ca
from controlagent.session import cached_agents

#: Classic plants, each with a requirement set it can meet (pm in deg, ts window in s).
PLANTS: list[tuple[str, float, tuple[float, float]]] = [
    ("5/(s+2)", 60, (0.5, 3)),
    ("1/(s*(s+1))", 45, (4, 12)),
    ("exp(-0.5*s)/(2*s+1)", 45, (3, 12)),
    ("10/(s^2+0.4*s+4)", 45, (1, 5)),
    ("19.95/(s+0.3897)", 71.54, (0.005, 3.726)),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", default="llamacpp")
    parser.add_argument("--max-iter", type=int, default=None, help="iteration budget (default: the agent's)")
    parser.add_argument("--threads", type=int, default=None, help="llama.cpp threads (default: the physical cores)")
    args = parser.parse_args()
    print(f"load average (1 min) before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    ca.close()
    rows = []
    start_all = time.perf_counter()
    loads = 0
    for i, (plant, pm, ts) in enumerate(PLANTS, 1):
        start = time.perf_counter()
        d = ca.design(plant, pm=pm, ts=ts, protocol="paper", backend=args.backend, max_iter=args.max_iter,
                      n_threads=args.threads)
        wall = time.perf_counter() - start
        loads += d.load_seconds > 0
        rows.append((i, plant, d, wall))
        if i == 1:
            print(f"model: {d.model} (backend {d.backend}); load {d.load_seconds:.2f} s "
                  f"(paid by call 1, reported as Design.load_seconds)")
    print(f"\n{'call':>4}  {'plant':<22} {'ok':<3} {'iters':>5} {'wall s':>7} {'load s':>7} {'loop s':>7} "
          f"{'(wall-load)/iter':>16}")
    per_iter = []
    for i, plant, d, wall in rows:
        rate = (wall - d.load_seconds) / max(d.iterations, 1)
        if i > 1:
            per_iter.append(rate)
        print(f"{i:>4}  {plant:<22} {'yes' if d.success else 'no':<3} {d.iterations:>5} {wall:>7.2f} "
              f"{d.load_seconds:>7.2f} {d.seconds:>7.2f} {rate:>16.2f}")
    print(f"\nmodel loads: {loads} in {len(rows)} calls; agents cached now: {len(cached_agents())}")
    print(f"calls 2-{len(rows)}: median {statistics.median(per_iter):.2f} s, max {max(per_iter):.2f} s of wall time "
          f"per design iteration (target <= 3 s on a quiet machine)")
    print(f"total {time.perf_counter() - start_all:.1f} s; load average (1 min) after: {os.getloadavg()[0]:.2f}")
    ca.close()


if __name__ == "__main__":
    main()
