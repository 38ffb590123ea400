"""Many plants from a CSV through ``ca.design`` with the expert, one result line each.

Run: ``python examples/batch.py [CSV]`` (default: ``plants.csv`` beside this script, with
the columns ``plant,pm,ts_min,ts_max``). Prints a table and exits 1 if any design failed.
"""

import csv
import sys
from pathlib import Path

import controlagent as ca

path = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("plants.csv")
failed = 0
print(f"{'plant':<28} {'agent':>5} {'iter':>4} {'PM deg':>8} {'Ts s':>9}  result")
with path.open(newline="") as f:
    for row in csv.DictReader(f):
        d = ca.design(row["plant"], pm=float(row["pm"]), ts=(float(row["ts_min"]), float(row["ts_max"])),
                      backend="expert")
        m = d.metrics
        pm = f"{m.phase_margin:8.2f}" if m else f"{'-':>8}"
        ts = f"{m.settling_time:9.4f}" if m and m.settling_time is not None else f"{'-':>9}"
        print(f"{row['plant']:<28} {d.agent:>5} {d.iterations:>4} {pm} {ts}  {'ok' if d.success else d.reason}")
        failed += not d.success
print(f"{failed} of the designs failed" if failed else "every design met its requirements")
sys.exit(1 if failed else 0)
