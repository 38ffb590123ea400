"""Design with controlagent, then analyse the result with python-control's own tools.

Run: ``python examples/python_control.py [OUT_DIR]`` (figures go to OUT_DIR, default
``example-out``). Uses the rule-based expert, so no language model is needed.
"""

import sys
from pathlib import Path

import control as ct
import matplotlib
import numpy as np

import controlagent as ca

matplotlib.use("Agg")  # this script only writes files; in a notebook leave the backend alone
import matplotlib.pyplot as plt  # noqa: E402

out = Path(sys.argv[1] if len(sys.argv) > 1 else "example-out")
out.mkdir(parents=True, exist_ok=True)

G = ct.tf([19.95], [1, 0.3897])
design = ca.design(G, pm=71.54, ts=(0.005, 3.726), backend="expert")
print(f"success={design.success} after {design.iterations} iteration(s): {design.reason}")
print(f"K(s) = {design.controller}")

K = design.controller.to_control()  # a control.TransferFunction
L = G * K
T = ct.feedback(L, 1)
gm, pm, wpc, wgc = ct.margin(L)
ts = design.metrics.settling_time
t = np.linspace(0, 10 * ts, 20001)  # long enough to settle, fine enough for 1%
info = ct.step_info(T, T=t)
print(f"controlagent: PM = {design.metrics.phase_margin:.2f} deg, Ts = {ts:.4f} s")
print(f"python-control: PM = {pm:.2f} deg, Ts = {info['SettlingTime']:.4f} s, overshoot = {info['Overshoot']:.2f} %")
assert abs(info["SettlingTime"] - ts) <= 0.01 * ts, "the two settling times disagree by more than 1%"

ct.bode_plot(L)
plt.gcf().savefig(out / "bode.png", dpi=100)
plt.close("all")
ct.step_response(T, t).plot()
plt.gcf().savefig(out / "step.png", dpi=100)
plt.close("all")
print(f"figures: {out / 'bode.png'}, {out / 'step.png'}")
