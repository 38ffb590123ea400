"""The expert's design text: what it measured and why it picked the knobs, with the numbers.

Every clause names the figures it rests on, so the traces can teach a small model;
a text is clipped to :data:`MAX_DESIGN_CHARS` at a word.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from controlagent.agents.bandwidth import Option
from controlagent.agents.family_search import Found, Trial
from controlagent.agents.phase_geometry import CANCEL, Facts, Range, Shape, gm_short, plant_phase_margin, pole_of_first_order

MAX_DESIGN_CHARS = 400


def sig3(x: float) -> str:
    """A number in three significant digits, as every design text writes it."""
    return f"{x:.3g}"


def observe(f: Facts, a: Any) -> str:
    """One clause about the previous result, with its numbers."""
    perf = getattr(a, "performance", None)
    if perf is None:
        return "The last answer could not be turned into a controller"
    if not perf.stable or perf.settling_time is None:
        worst = max((p.real for p in perf.closed_loop_poles), default=float("nan"))
        where = f" (closed-loop pole at real part {worst:+.3g})" if math.isfinite(worst) else ""
        return f"The loop was unstable{where}"
    pm, pmin = perf.phase_margin, f.req.phase_margin_min
    pm_txt = ("PM is infinite" if math.isinf(pm) else
              f"PM {pm:.1f} deg has {pm - pmin:.1f} deg to spare" if pm >= pmin else
              f"PM {pm:.1f} deg is {pmin - pm:.1f} deg short of {pmin:.3g}")
    ts = perf.settling_time
    if ts > f.ts_hi:
        ts_txt = f"Ts {sig3(ts)} s is {(ts - f.ts_hi) / f.ts_hi * 100:.0f}% over the {sig3(f.ts_hi)} s limit"
    elif ts < f.ts_lo:
        ts_txt = f"Ts {sig3(ts)} s is under the {sig3(f.ts_lo)} s minimum"
    else:
        ts_txt = f"Ts {sig3(ts)} s is inside [{sig3(f.ts_lo)}, {sig3(f.ts_hi)}] s"
    text = f"{ts_txt} while {pm_txt}" if pm >= pmin else f"{ts_txt} and {pm_txt}"
    gm = gm_short(f, perf)
    if gm > 0:
        text += f"; GM {perf.gain_margin:.1f} dB is {gm:.1f} dB short"
    omax = f.req.overshoot_max
    if omax is not None and perf.overshoot is not None and perf.overshoot > omax:
        text += f"; overshoot {perf.overshoot:.0f}% is over {omax:.3g}%"
    return text


def shape_text(f: Facts, shape: Shape, w: float) -> str:
    """Why these shape knobs at crossover ``w``: the plant's phase there and the margin aimed at."""
    if shape.how == CANCEL:
        b = pole_of_first_order(f.plant)
        core = f"beta_b = {sig3(shape.beta_b)} puts the PI zero on the pole at -{sig3(b)}, leaving L ~ omega_L/s"
        if f.plant.delay:
            core += f" and PM ~ 90 - omega_L*tau = {shape.pm_expected:.0f} deg"
        return core
    g = round(plant_phase_margin(f.plant, w)) + 0
    knobs = f"beta_b = {sig3(shape.beta_b)}"
    if shape.beta_l is not None and shape.beta_l > 1.0:
        knobs += f", beta_l = {sig3(shape.beta_l)}"
    return (f"G alone leaves {g} deg of phase margin there, so {knobs} ({shape.how}) "
            f"aims PM at {shape.pm_expected:.0f} deg")


def clip_text(text: str) -> str:
    """``text`` cut at a word to at most :data:`MAX_DESIGN_CHARS` characters."""
    if len(text) <= MAX_DESIGN_CHARS:
        return text
    cut = text[:MAX_DESIGN_CHARS - 1]
    return cut[:cut.rfind(" ")].rstrip(",;") + "."


def reach_text(f: Facts, rng: Range, shape: Shape) -> str:
    """A sentence saying the margin is out of reach of this structure ('' when it is not)."""
    if rng.reachable:
        return ""
    return (f" No crossover gives {f.req.phase_margin_min:.3g} deg with this structure, so I take the one "
            f"with the most phase ({shape.pm_expected:.1f} deg).")


def first_text(f: Facts, o: Option, rng: Range) -> str:
    """The design text of a first design: the settling-time aim, the rule that gave omega_L, the shape."""
    w, w0, shape = o.w, o.w0, o.shape
    why = f"Aiming at Ts {sig3(f.ts_goal)} s in [{sig3(f.ts_lo)}, {sig3(f.ts_hi)}] s with {o.rule} gives omega_L = {sig3(w)} rad/s"
    if f.plant.delay:
        why += f" (below pi/(4 tau) = {sig3(math.pi / 4 / f.plant.delay)})"
    if f.w_unstable > 0 and w > w0 * 1.01:
        why += f", raised to where the phase exists, well above the unstable pole at {sig3(f.w_unstable)}"
    elif f.zones and abs(w - w0) > 0.01 * w0:
        why += ", moved off the lightly damped resonance"
    return clip_text(f"{why}; {shape_text(f, shape, w)}.{reach_text(f, rng, shape)}")


def knob_text(knobs: Sequence[float]) -> str:
    """``omega_L = ..., beta_b = ...[, beta_l = ...]`` in three significant digits."""
    names = ("omega_L", "beta_b", "beta_l")
    return ", ".join(f"{n} = {sig3(v)}" for n, v in zip(names, knobs) if n != "beta_l" or v > 1.0)


def _figures(t: Trial) -> tuple[float, float]:
    """(settling time, phase margin) of a measured trial; NaN where there is none."""
    perf = t.performance
    if perf is None or perf.settling_time is None:
        return math.nan, math.nan
    return perf.settling_time, perf.phase_margin


def found_rule(t: Trial) -> str:
    """The design-table rule of a design the family search found, with its measured figures."""
    ts, pm = _figures(t)
    return f"{t.origin}, found by the family search: Ts {sig3(ts)} s, PM {pm:.1f} deg"


def found_text(f: Facts, a: Any, why: str, found: Found, t: Trial) -> str:
    """The design text of a design the family search found: why it ran, the design and its measured figures."""
    ts, pm = _figures(t)
    seeds = "classic rules" if found.classic else "the phase geometry and my earlier designs"
    return clip_text(f"{observe(f, a)}, and my bandwidth search has stalled ({why}), so I measured designs across the "
                     f"family, seeded by {seeds}: {t.origin} gives {knob_text(t.knobs)}, measured Ts "
                     f"{sig3(ts)} s and PM {pm:.1f} deg.")


def trade_off(f: Facts, found: Found, t: Trial) -> str:
    """The closest trade-off in words: the settling time kept at the PM bound, or the most phase found."""
    ts, pm = _figures(t)
    pmin = f.req.phase_margin_min
    if found.closest is None:
        return f"none keeps PM >= {pmin:.3g} deg; the nearest has PM {pm:.1f} deg and Ts {sig3(ts)} s"
    which = "fastest" if ts > f.ts_hi else "slowest" if ts < f.ts_lo else "closest"
    return f"the {which} that keeps PM >= {pmin:.3g} deg settles in {sig3(ts)} s against [{sig3(f.ts_lo)}, {sig3(f.ts_hi)}] s"


def no_design_rule(f: Facts, found: Found, t: Trial) -> str:
    """The design-table rule of the closest trade-off, saying plainly that no design was found."""
    return (f"no design of this structure meets every requirement ({found.tried} measured by the family search); "
            f"closest trade-off: {trade_off(f, found, t)}")


def no_design_text(f: Facts, a: Any, why: str, found: Found, t: Trial) -> str:
    """The design text when the family search found no design: said plainly, with the closest trade-off."""
    seeds = "SIMC seeds, the phase geometry" if found.classic else "the phase geometry, my earlier designs"
    knobs = "omega_L, beta_b, beta_l" if f.lead else "omega_L, beta_b"
    return clip_text(f"No design of this structure that I could find meets every requirement: of {found.tried} designs "
                     f"measured ({seeds} and a search over {knobs}), "
                     f"{trade_off(f, found, t)}, at {knob_text(t.knobs)}, which I answer as the closest trade-off "
                     f"({why}). {observe(f, a)}.")
