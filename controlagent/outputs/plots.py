"""Bode and step-response pictures of a design: matplotlib Figures, or PNG files.

The Bode plot marks the gain crossover, the measured margins and the *required* phase
margin, with PASS/FAIL in its title; the step plot shows the ±2% band, the required
settling window and the measured Ts, and an unstable loop's response is drawn diverging
with a note. ``d.plot()`` in the library and the CLI's ``bode.png``/``step.png`` use the
same functions.

Import this module only when plotting: it pulls in matplotlib (never pyplot, so the
user's matplotlib backend and open figures are left alone). The figures render in a
notebook by themselves (PNG), with or without pyplot.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from matplotlib.figure import Figure

from controlagent.control.evaluator import Performance, closed_loop, final_value, step_response
from controlagent.control.response import SETTLING_BAND
from controlagent.control.margins import Loop, LoopPhase
from controlagent.control.loopshape import Controller
from controlagent.outputs.files import prepare_dir, save_figure
from controlagent.control.plant import Plant
from controlagent.control.requirements import Requirements

PASS_COLOR, FAIL_COLOR, REQ_COLOR = "tab:green", "tab:red", "tab:orange"


class PlotFigure(Figure):
    """A matplotlib Figure that shows itself as a PNG in a notebook (no pyplot needed)."""

    def _repr_png_(self) -> bytes:
        buf = io.BytesIO()
        self.savefig(buf, format="png", dpi=100)
        return buf.getvalue()


class DesignFigures(NamedTuple):
    """The two pictures of a loop: ``bode`` and ``step`` (both :class:`PlotFigure`)."""

    bode: Figure
    step: Figure

    def _repr_html_(self) -> str:
        import base64

        imgs = "".join(f'<img src="data:image/png;base64,{base64.b64encode(f._repr_png_()).decode()}" '
                       f'alt="{name}" style="max-width:49%"/>' for name, f in zip(self._fields, self))
        return f"<div>{imgs}</div>"


def _freq_range(perf: Performance, plant: Plant, controller: Controller) -> np.ndarray:
    marks = [w for w in (*perf.gain_crossovers, *perf.phase_crossovers[:3]) if w]
    roots = [abs(r) for r in (*plant.poles, *plant.zeros) if abs(r) > 0]
    ref = marks + roots + [controller.params.get("omega_L", 0.0) or 1.0]
    lo, hi = min(ref) / 30, max(ref) * 30
    return np.geomspace(lo, hi, 1500)


def _verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def bode_figure(plant: Plant, controller: Controller, perf: Performance, req: Requirements | None = None) -> Figure:
    """Open-loop Bode plot of L = G K: crossover, margins and the required phase margin marked."""
    loop = Loop(np.convolve(plant.num, controller.num), np.convolve(plant.den, controller.den), plant.delay)
    w = _freq_range(perf, plant, controller)
    mag_db = 20 * np.log10(np.abs(loop.resp_vec(w)))
    phase = LoopPhase(loop)
    ph = np.degrees(phase.vec(w))
    ph -= 360.0 * np.floor((ph[0] + 270.0) / 360.0)
    fig = PlotFigure(figsize=(7.5, 6.0))
    ax_m, ax_p = fig.subplots(2, 1, sharex=True)
    ax_m.semilogx(w, mag_db, color="tab:blue", label="|L|")
    ax_m.axhline(0, color="0.5", lw=0.8, ls="--")
    ax_m.set_ylabel("|L(jw)| [dB]")
    ax_p.semilogx(w, ph, color="tab:blue")
    centre = perf.gain_crossover or perf.phase_crossover or w[len(w) // 2]
    ref = -180.0 + 360.0 * round((np.interp(centre, w, ph) + 180.0) / 360.0)
    ax_p.axhline(ref, color="0.5", lw=0.8, ls="--")
    ax_p.set_ylabel("arg L(jw) [deg]")
    ax_p.set_xlabel("frequency [rad/s]")
    pm_ok = req is None or perf.phase_margin >= req.phase_margin_min
    color = PASS_COLOR if pm_ok else FAIL_COLOR
    if req is not None:
        need = ref + req.phase_margin_min
        ax_p.axhline(need, color=REQ_COLOR, lw=1.2, ls=":")
        ax_p.text(w[0], need, f" required PM >= {req.phase_margin_min:.4g} deg", color=REQ_COLOR, fontsize=8,
                  va="bottom")
    if perf.gain_crossover:
        wc = perf.gain_crossover
        ph_c = float(np.interp(wc, w, ph))
        for ax in (ax_m, ax_p):
            ax.axvline(wc, color=color, lw=0.9)
        ax_m.plot([wc], [0.0], "o", color=color)
        ax_p.plot([wc], [ph_c], "o", color=color)
        ax_p.annotate("", xy=(wc, ph_c), xytext=(wc, ph_c - perf.phase_margin),
                      arrowprops={"arrowstyle": "<->", "color": color})
        ax_p.text(wc * 1.1, ph_c - perf.phase_margin / 2, f"PM = {perf.phase_margin:.4g} deg\nwc = {wc:.4g} rad/s",
                  color=color, fontsize=9, va="center")
    else:
        ax_p.text(0.02, 0.05, "no gain crossover: the phase margin is infinite", transform=ax_p.transAxes,
                  fontsize=9, color=color)
    if perf.phase_crossover and math.isfinite(perf.gain_margin):
        wp = perf.phase_crossover
        for ax in (ax_m, ax_p):
            ax.axvline(wp, color="tab:purple", lw=0.9)
        ax_m.annotate("", xy=(wp, 0), xytext=(wp, -perf.gain_margin),
                      arrowprops={"arrowstyle": "<->", "color": "tab:purple"})
        ax_m.text(wp * 1.1, -perf.gain_margin / 2, f"GM = {perf.gain_margin:.4g} dB\nw180 = {wp:.4g} rad/s",
                  color="tab:purple", fontsize=9, va="center")
    focus = w <= 5 * max([x for x in (perf.gain_crossover, perf.phase_crossover) if x] or [w[-1]])
    lo_ph, hi_ph = float(ph[focus].min()), float(ph[focus].max())
    top = max(hi_ph, ref + (req.phase_margin_min if req else 0.0))
    ax_p.set_ylim(min(lo_ph, ref) - 20, top + 20)
    title = "Open loop L = G K" + (f" (exact delay {plant.delay:g} s)" if plant.delay else "")
    if req is not None:
        title += f"\nPM {perf.phase_margin:.4g} deg, required >= {req.phase_margin_min:.4g} deg: {_verdict(pm_ok)}"
    if not perf.stable:
        title += "  (closed loop UNSTABLE)"
    ax_m.set_title(title, fontsize=10, color="black" if pm_ok and perf.stable else FAIL_COLOR)
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def step_data(plant: Plant, controller: Controller, perf: Performance, req: Requirements | None = None,
              pade_order: int = 5, t: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop unit step response ``(t, y)``; an unstable loop's is drawn until it has clearly diverged.

    The samples come from the evaluator's own routine (:mod:`controlagent.control.response`, the
    exact delay included); the Padé model of ``pade_order`` only sizes the horizon of an
    unstable loop. Without ``t`` the horizon covers the settling time and the required
    window (stable) or about five growth time constants (unstable).
    """
    if t is None:
        if perf.stable:
            ts = perf.settling_time or 0.0
            t_end = max(ts * 1.6, (req.settling_time_max * 1.2) if req else 0.0, 1e-9)
            t = np.linspace(0, t_end if t_end > 1e-9 else 10.0, 2000)
        else:
            num, char, _ = closed_loop(plant, controller, pade_order)
            poles = np.roots(char) if len(char) > 1 else np.array([])
            grow = max((p.real for p in poles), default=0.0)
            freq = max((abs(p.imag) for p in poles), default=1.0) or 1.0
            t_end = 5.0 / grow if grow > 1e-9 else 20 * math.pi / freq
            t = np.linspace(0, min(max(t_end, 1e-6), 1e6), 2000)
    t = np.asarray(t, float)
    resp = step_response(plant, controller, t_end=max(float(t[-1]), 1e-12))
    if resp is None:
        raise ValueError("the loop is ill-posed: it has no step response")
    keep = np.isfinite(resp.y)
    return t, np.interp(t, resp.t[keep], resp.y[keep])


def step_figure(plant: Plant, controller: Controller, perf: Performance, req: Requirements | None = None,
                pade_order: int = 5) -> Figure:
    """Closed-loop unit step response with the ±2% band, Ts and the required window (PASS/FAIL in the title)."""
    fig = PlotFigure(figsize=(7.5, 4.2))
    ax = fig.subplots()
    label = "y(t)" + (" (exact delay)" if plant.delay else "")
    stable = perf.stable
    try:
        t, y = step_data(plant, controller, perf, req, pade_order)
    except (ValueError, np.linalg.LinAlgError, ArithmeticError):
        t = y = None
    title = "Closed-loop unit step response"
    if not stable:
        worst = max((p.real for p in perf.closed_loop_poles), default=float("nan"))
        note = "closed loop UNSTABLE: the response diverges" + (
            f" (closed-loop pole at real part {worst:.3g})" if math.isfinite(worst) else "")
        if t is not None and np.all(np.isfinite(y)):
            ax.plot(t, y, color=FAIL_COLOR, label=label)
            ax.legend(loc="upper left", fontsize=8)
        ax.text(0.02, 0.8, note, ha="left", va="top", transform=ax.transAxes, color=FAIL_COLOR, fontsize=9,
                bbox={"facecolor": "white", "edgecolor": FAIL_COLOR, "alpha": 0.9})
        title += ": FAIL (unstable)"
        title_color = FAIL_COLOR
    else:
        y_ss = final_value(plant, controller)
        ax.plot(t, y, color="tab:blue", label=label)
        ax.axhspan(y_ss * (1 - SETTLING_BAND), y_ss * (1 + SETTLING_BAND), color=PASS_COLOR, alpha=0.15,
                   label="±2% band")
        ax.axhline(y_ss, color="0.5", lw=0.8, ls="--")
        if req is not None:
            ax.axvspan(req.settling_time_min, req.settling_time_max, color=REQ_COLOR, alpha=0.12,
                       label=f"required Ts window [{req.settling_time_min:.4g}, {req.settling_time_max:.4g}] s")
            if req.overshoot_max is not None:
                ax.axhline(y_ss * (1 + req.overshoot_max / 100), color=REQ_COLOR, lw=1.0, ls=":",
                           label=f"overshoot limit {req.overshoot_max:.4g}%")
        ts = perf.settling_time
        ok = req is None or (ts is not None and req.settling_time_min <= ts <= req.settling_time_max)
        if ts is not None:
            ax.axvline(ts, color=PASS_COLOR if ok else FAIL_COLOR, lw=1.2)
            ax.text(ts, ax.get_ylim()[0], f" Ts = {ts:.4g} s", color=PASS_COLOR if ok else FAIL_COLOR,
                    va="bottom", fontsize=9)
        if req is not None:
            title += (f"\nTs {ts:.4g} s" if ts is not None else "\nnever settles") + (
                f", required in [{req.settling_time_min:.4g}, {req.settling_time_max:.4g}] s: {_verdict(ok)}")
        ax.legend(loc="lower right", fontsize=8)
        title_color = "black" if ok else FAIL_COLOR
    ax.set_xlabel("time [s]")
    ax.set_ylabel("output y(t)")
    ax.set_title(title, fontsize=10, color=title_color)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def design_figures(plant: Plant, controller: Controller, perf: Performance, req: Requirements | None = None,
                   pade_order: int = 5) -> DesignFigures:
    """Both pictures as Figures (what ``Design.plot()`` returns)."""
    return DesignFigures(bode_figure(plant, controller, perf, req), step_figure(plant, controller, perf, req, pade_order))


def bode_plot(plant: Plant, controller: Controller, perf: Performance, path: str | Path,
              req: Requirements | None = None) -> Path:
    """Write :func:`bode_figure` as a PNG file."""
    return save_figure(bode_figure(plant, controller, perf, req), Path(path), dpi=110)


def step_plot(plant: Plant, controller: Controller, perf: Performance, path: str | Path,
              req: Requirements | None = None, pade_order: int = 5) -> Path:
    """Write :func:`step_figure` as a PNG file."""
    return save_figure(step_figure(plant, controller, perf, req, pade_order), Path(path), dpi=110)


def design_plots(plant: Plant, controller: Controller, perf: Performance, out_dir: str | Path,
                 req: Requirements | None = None) -> dict[str, Path]:
    """Write ``bode.png`` and ``step.png`` into ``out_dir`` and return their paths."""
    out = prepare_dir(Path(out_dir))
    return {"bode": bode_plot(plant, controller, perf, out / "bode.png", req),
            "step": step_plot(plant, controller, perf, out / "step.png", req)}


def figures_for(obj: Any, which: str | None = None, pade_order: int = 5) -> Any:
    """``obj.plot()`` of a Design or Evaluation: both figures, or the one ``which`` names."""
    from controlagent.errors import ControlAgentError

    if obj.controller is None or obj.metrics is None:
        raise ControlAgentError("no controller was produced, so there is nothing to plot")
    if which not in (None, "bode", "step"):
        raise ControlAgentError(f"which must be 'bode', 'step' or None (both), not {which!r}")
    if which == "bode":
        return bode_figure(obj.plant, obj.controller, obj.metrics, obj.requirements)
    if which == "step":
        return step_figure(obj.plant, obj.controller, obj.metrics, obj.requirements, pade_order)
    return design_figures(obj.plant, obj.controller, obj.metrics, obj.requirements, pade_order)
