"""Bode and step-response plots of a design, written as PNG files.

Import this module only when plotting: it pulls in matplotlib (never pyplot, so the
user's matplotlib backend and open figures are left alone).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from controlagent.analysis import SETTLING_BAND, Performance, _Loop, _Phase, step_response
from controlagent.loopshape import Controller
from controlagent.outputs import prepare_dir, save_figure
from controlagent.plant import Plant
from controlagent.requirements import Requirements


def _freq_range(perf: Performance, plant: Plant, controller: Controller) -> np.ndarray:
    marks = [w for w in (*perf.gain_crossovers, *perf.phase_crossovers[:3]) if w]
    roots = [abs(r) for r in (*plant.poles, *plant.zeros) if abs(r) > 0]
    ref = marks + roots + [controller.params.get("omega_L", 0.0) or 1.0]
    lo, hi = min(ref) / 30, max(ref) * 30
    return np.geomspace(lo, hi, 1500)


def bode_plot(plant: Plant, controller: Controller, perf: Performance, path: str | Path) -> Path:
    """Open-loop Bode plot of L = G K with crossovers and both margins marked."""
    loop = _Loop(np.convolve(plant.num, controller.num), np.convolve(plant.den, controller.den), plant.delay)
    w = _freq_range(perf, plant, controller)
    mag_db = 20 * np.log10(np.abs(loop.resp_vec(w)))
    phase = _Phase(loop)
    ph = np.degrees(phase.vec(w))
    ph -= 360.0 * np.floor((ph[0] + 270.0) / 360.0)
    fig = Figure(figsize=(7.5, 6.0))  # no pyplot: the user's matplotlib backend stays as it is
    ax_m, ax_p = fig.subplots(2, 1, sharex=True)
    ax_m.semilogx(w, mag_db, color="tab:blue")
    ax_m.axhline(0, color="0.5", lw=0.8, ls="--")
    ax_m.set_ylabel("|L(jw)| [dB]")
    ax_p.semilogx(w, ph, color="tab:blue")
    ref = -180.0 + 360.0 * round((np.interp(perf.phase_crossover or w[len(w) // 2], w, ph) + 180.0) / 360.0)
    ax_p.axhline(ref, color="0.5", lw=0.8, ls="--")
    ax_p.set_ylabel("arg L(jw) [deg]")
    ax_p.set_xlabel("frequency [rad/s]")
    if perf.gain_crossover:
        wc = perf.gain_crossover
        ph_c = float(np.interp(wc, w, ph))
        for ax in (ax_m, ax_p):
            ax.axvline(wc, color="tab:green", lw=0.9)
        ax_p.annotate("", xy=(wc, ph_c), xytext=(wc, ph_c - perf.phase_margin),
                      arrowprops={"arrowstyle": "<->", "color": "tab:green"})
        ax_p.text(wc * 1.1, ph_c - perf.phase_margin / 2, f"PM = {perf.phase_margin:.1f} deg\nwc = {wc:.3g} rad/s",
                  color="tab:green", fontsize=9, va="center")
    if perf.phase_crossover and math.isfinite(perf.gain_margin):
        wp = perf.phase_crossover
        for ax in (ax_m, ax_p):
            ax.axvline(wp, color="tab:red", lw=0.9)
        ax_m.annotate("", xy=(wp, 0), xytext=(wp, -perf.gain_margin),
                      arrowprops={"arrowstyle": "<->", "color": "tab:red"})
        ax_m.text(wp * 1.1, -perf.gain_margin / 2, f"GM = {perf.gain_margin:.1f} dB\nw180 = {wp:.3g} rad/s",
                  color="tab:red", fontsize=9, va="center")
    focus = w <= 5 * max([x for x in (perf.gain_crossover, perf.phase_crossover) if x] or [w[-1]])
    lo_ph, hi_ph = float(ph[focus].min()), float(ph[focus].max())
    ax_p.set_ylim(min(lo_ph, ref) - 20, max(hi_ph, ref) + 20)
    title = "Open loop L = G K" + (f" (exact delay {plant.delay:g} s)" if plant.delay else "")
    ax_m.set_title(title)
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=110)
    return path


def step_plot(plant: Plant, controller: Controller, perf: Performance, path: str | Path,
              req: Requirements | None = None, pade_order: int = 5) -> Path:
    """Closed-loop unit step response with the ±2% band, Ts and the required window."""
    fig = Figure(figsize=(7.5, 4.2))
    ax = fig.subplots()
    resp = step_response(plant, controller, pade_order)
    if resp is None:
        ax.text(0.5, 0.5, "closed loop unstable: no step response to show", ha="center", va="center",
                transform=ax.transAxes, color="tab:red")
    else:
        ts = perf.settling_time or 0.0
        t_end = max(ts * 1.6, (req.settling_time_max * 1.2) if req else 0.0, 1e-9)
        t = np.linspace(0, t_end, 2000)
        y, y_ss = resp(t), resp.final_value
        label = "y(t)" + (f" (Padé {pade_order} delay model)" if plant.delay else "")
        ax.plot(t, y, color="tab:blue", label=label)
        ax.axhspan(y_ss * (1 - SETTLING_BAND), y_ss * (1 + SETTLING_BAND), color="tab:green", alpha=0.15,
                   label="±2% band")
        ax.axhline(y_ss, color="0.5", lw=0.8, ls="--")
        if perf.settling_time is not None:
            ax.axvline(ts, color="tab:green", lw=1.0)
            ax.text(ts, ax.get_ylim()[0], f" Ts = {ts:.4g} s", color="tab:green", va="bottom", fontsize=9)
        if req is not None:
            ax.axvspan(req.settling_time_min, req.settling_time_max, color="tab:orange", alpha=0.08,
                       label="required Ts window")
        ax.legend(loc="lower right", fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("output")
    ax.set_title("Closed-loop unit step response")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    save_figure(fig, path, dpi=110)
    return path


def design_plots(plant: Plant, controller: Controller, perf: Performance, out_dir: str | Path,
                 req: Requirements | None = None) -> dict[str, Path]:
    """Write ``bode.png`` and ``step.png`` into ``out_dir`` and return their paths."""
    out = Path(out_dir)
    out = prepare_dir(out)
    return {"bode": bode_plot(plant, controller, perf, out / "bode.png"),
            "step": step_plot(plant, controller, perf, out / "step.png", req)}
