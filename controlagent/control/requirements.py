"""Design requirements, per-requirement verdicts, normalised errors and feedback text.

>>> req = Requirements(phase_margin_min=60, settling_time_min=0.5, settling_time_max=3.0,
...                    steadystate_error_max=1e-4)
>>> parse_ts_window("0.005:3.726")
(0.005, 3.726)
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass
from collections.abc import Mapping
from typing import Any

from controlagent.control.evaluator import Performance
from controlagent.arguments import requirement_arguments
from controlagent.errors import RequirementsError


@dataclass(frozen=True)
class Requirements:
    """What the closed loop must achieve. ``None`` leaves a requirement out.

    Stability is always required. Phase and gain margins are minimums (deg, dB); the
    settling time (2%, s) must fall inside ``[settling_time_min, settling_time_max]``;
    the unit-step steady-state error and the overshoot (%) are maximums.
    """

    phase_margin_min: float
    settling_time_min: float
    settling_time_max: float
    steadystate_error_max: float | None = None
    gain_margin_min: float | None = None
    overshoot_max: float | None = None

    def __post_init__(self) -> None:
        validate(self)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Requirements":
        """From a mapping with the keys of ControlEval tasks (extra keys are ignored)."""
        keys = ("phase_margin_min", "settling_time_min", "settling_time_max",
                "steadystate_error_max", "gain_margin_min", "overshoot_max")
        return cls(**{k: d[k] for k in keys if k in d and d[k] is not None})

    def describe(self) -> str:
        """One line an engineer (or an LLM) reads, e.g. ``PM >= 60 deg, 0.5 <= Ts <= 3 s``."""
        parts = [f"phase margin >= {self.phase_margin_min:g} deg",
                 f"settling time (2%) between {self.settling_time_min:g} s and {self.settling_time_max:g} s"]
        return "closed-loop stable, " + ", ".join(parts + self._optional(long=True))

    def brief(self) -> str:
        """The compact prompts' line, e.g. ``stable, PM >= 60 deg, Ts in [0.5, 3] s, sse <= 0.0001``."""
        parts = [f"stable, PM >= {self.phase_margin_min:.4g} deg",
                 f"Ts in [{self.settling_time_min:.4g}, {self.settling_time_max:.4g}] s"]
        return ", ".join(parts + self._optional(long=False))

    def _optional(self, long: bool) -> list[str]:
        """The optional requirements that are set, in full words (``:g``) or short (4 digits)."""
        out = []
        for field_, name, short, op, unit in _OPTIONAL:
            value = getattr(self, field_)
            if value is not None:
                out.append(f"{name if long else short} {op} {value:{'g' if long else '.4g'}}{unit}")
        return out


#: (field, long name, short name, operator, unit) of the optional requirements, in prompt order.
_OPTIONAL = (("steadystate_error_max", "steady-state error", "sse", "<=", ""),
             ("gain_margin_min", "gain margin", "GM", ">=", " dB"),
             ("overshoot_max", "overshoot", "overshoot", "<=", "%"))


def _finite(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        raise RequirementsError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def validate(req: Requirements) -> None:
    """Reject contradictory or impossible requirement sets, saying why."""
    pm = _finite("phase_margin_min", req.phase_margin_min)
    if pm >= 180:
        raise RequirementsError(f"a phase margin of {pm:g} deg is impossible: margins lie below 180 deg")
    if pm < 0:
        raise RequirementsError(f"phase_margin_min must be >= 0 deg, got {pm:g}")
    lo = _finite("settling_time_min", req.settling_time_min)
    hi = _finite("settling_time_max", req.settling_time_max)
    if lo < 0:
        raise RequirementsError(f"settling_time_min must be >= 0 s, got {lo:g}")
    if hi <= lo:
        raise RequirementsError(f"the settling-time window [{lo:g}, {hi:g}] s is empty")
    if req.steadystate_error_max is not None and _finite("steadystate_error_max", req.steadystate_error_max) < 0:
        raise RequirementsError("steadystate_error_max must be >= 0")
    if req.gain_margin_min is not None and _finite("gain_margin_min", req.gain_margin_min) < 0:
        raise RequirementsError("gain_margin_min must be >= 0 dB")
    if req.overshoot_max is not None and _finite("overshoot_max", req.overshoot_max) < 0:
        raise RequirementsError("overshoot_max must be >= 0 %")


def parse_ts_window(text: str) -> tuple[float, float]:
    """Parse ``MIN:MAX`` (seconds) into a tuple, with a clear error."""
    parts = text.split(":")
    if len(parts) != 2:
        raise RequirementsError(f"settling-time window {text!r} must look like MIN:MAX, e.g. 0.5:3")
    try:
        lo, hi = strict_float(parts[0]), strict_float(parts[1])
    except ValueError:
        raise RequirementsError(f"settling-time window {text!r} must hold two numbers") from None
    return lo, hi


def strict_float(text: str) -> float:
    """``float(text)`` without Python's extras: ``0_5`` (digit grouping) is refused, not read as 5.

    >>> strict_float(" 2.5e-1 ")
    0.25
    """
    if "_" in text:
        raise ValueError(f"{text!r} is not a number")
    return float(text)


@dataclass(frozen=True)
class Verdict:
    """Whether one requirement holds, with the measured value and a sentence about it."""

    ok: bool
    measured: float | bool | None
    required: str
    message: str
    brief: str = ""  # the failure in a few words, for compact prompts (empty when ok)


@dataclass(frozen=True)
class Assessment:
    """All verdicts for one design; ``success`` when every one holds."""

    success: bool
    verdicts: dict[str, Verdict]

    @property
    def failed(self) -> list[str]:
        return [k for k, v in self.verdicts.items() if not v.ok]

    def feedback(self) -> str:
        """The failure sentences the next design iteration reads (empty on success)."""
        return " ".join(v.message for v in self.verdicts.values() if not v.ok)

    def brief(self) -> str:
        """The failures in a few words with their numbers, for compact prompts."""
        return "; ".join(v.brief for v in self.verdicts.values() if not v.ok)

    def to_dict(self) -> dict[str, Any]:
        def val(x: Any) -> Any:
            return ("inf" if x > 0 else "-inf") if isinstance(x, float) and math.isinf(x) else x
        return {k: {"ok": v.ok, "measured": val(v.measured), "required": v.required, "message": v.message}
                for k, v in self.verdicts.items()}


def assess(perf: Performance, req: Requirements) -> Assessment:
    """Check a measured design against the requirements (all must hold; ``docs/design-loop.md``)."""
    v: dict[str, Verdict] = {}
    if perf.stable:
        v["stability"] = Verdict(True, True, "stable", "The closed loop is stable.")
    else:
        worst = max((p.real for p in perf.closed_loop_poles), default=float("nan"))
        where = f" (a closed-loop pole sits at real part {worst:.3g})" if math.isfinite(worst) else ""
        v["stability"] = Verdict(False, False, "stable",
                                 f"The closed loop is unstable{where}; no settling time exists.", "unstable")
    pm, pm_min = perf.phase_margin, req.phase_margin_min
    if pm >= pm_min:
        v["phase_margin"] = Verdict(True, pm, f">= {pm_min:g} deg", f"Phase margin {_deg(pm)} meets {pm_min:g} deg.")
    else:
        v["phase_margin"] = Verdict(False, pm, f">= {pm_min:g} deg",
                                    f"Phase margin is {_deg(pm)}, short of the required {pm_min:g} deg "
                                    f"by {pm_min - pm:.1f} deg: the loop needs more phase at crossover.",
                                    f"PM {pm:.4g} short of >= {pm_min:g} deg")
    ts, lo, hi = perf.settling_time, req.settling_time_min, req.settling_time_max
    window = f"in [{lo:g}, {hi:g}] s"
    if ts is None and perf.stable and perf.unmeasured:
        v["settling_time"] = Verdict(False, None, window, f"The settling time is unknown: {perf.unmeasured}.",
                                     "Ts unknown")
    elif ts is None:
        v["settling_time"] = Verdict(False, None, window, "The response never settles, so the settling-time window "
                                     "cannot be met.", "never settles")
    elif ts > hi:
        v["settling_time"] = Verdict(False, ts, window, f"Settling time {ts:.4g} s is longer than the allowed {hi:g} s "
                                     f"({(ts - hi) / hi * 100:.0f}% too slow): the response must be faster.",
                                     f"Ts {ts:.4g} s > {hi:.4g} s, too slow")
    elif ts < lo:
        v["settling_time"] = Verdict(False, ts, window, f"Settling time {ts:.4g} s is shorter than the allowed minimum {lo:g} s: "
                                     "the response is faster than asked for.", f"Ts {ts:.4g} s < {lo:.4g} s, too fast")
    else:
        v["settling_time"] = Verdict(True, ts, window, f"Settling time {ts:.4g} s lies inside [{lo:g}, {hi:g}] s.")
    if req.steadystate_error_max is not None:
        v["steadystate_error"] = _at_most(
            perf.steadystate_error, req.steadystate_error_max, "", ("Steady-state error", "sse", "steadystate error"),
            "The steady-state error is undefined because the loop is unstable.", "more low-frequency loop gain is needed")
    if req.gain_margin_min is not None:
        gm, gmin = perf.gain_margin, req.gain_margin_min
        ok = gm >= gmin
        msg = (f"Gain margin {_db(gm)} meets {gmin:g} dB." if ok else
               f"Gain margin {_db(gm)} is below the required {gmin:g} dB.")
        v["gain_margin"] = Verdict(ok, gm, f">= {gmin:g} dB", msg, "" if ok else f"GM {gm:.4g} short of >= {gmin:g} dB")
    if req.overshoot_max is not None:
        v["overshoot"] = _at_most(perf.overshoot, req.overshoot_max, "%", ("Overshoot", "overshoot", "overshoot"),
                                  "The overshoot is undefined because the response does not settle.",
                                  "the loop is too lightly damped")
    return Assessment(all(x.ok for x in v.values()), v)


def _at_most(value: float | None, limit: float, unit: str, names: tuple[str, str, str], undefined: str,
             remedy: str) -> Verdict:
    """The verdict of an upper bound (steady-state error, overshoot); ``names`` = (message,
    brief, brief-when-undefined) spellings of the figure, ``undefined`` the message without a value."""
    title, short, missing = names
    ok = value is not None and value <= limit
    msg = (f"{title} {value:.3g}{unit} is within {limit:g}{unit}." if ok else undefined if value is None else
           f"{title} {value:.3g}{unit} exceeds {limit:g}{unit}: {remedy}.")
    brief = "" if ok else f"{missing} undefined" if value is None else f"{short} {value:.4g} over <= {limit:g}{unit}"
    return Verdict(ok, value, f"<= {limit:g}{unit}", msg, brief)


def _deg(x: float) -> str:
    return "infinite (no gain crossover)" if math.isinf(x) else f"{x:.2f} deg"


def _db(x: float) -> str:
    return "infinite" if math.isinf(x) else f"{x:.2f} dB"


def normalised_errors(perf: Performance, req: Requirements) -> dict[str, float | None]:
    """Settling-time and phase-margin errors in % (``docs/metrics.md``); 0 when the requirement holds.

    The settling-time error is ``None`` when the design has no settling time.
    """
    lo, hi, ts = req.settling_time_min, req.settling_time_max, perf.settling_time
    width = hi - lo
    if ts is None:
        ts_err = None
    elif ts > hi:
        ts_err = (ts - hi) / width * 100
    elif ts < lo:
        ts_err = (lo - ts) / width * 100
    else:
        ts_err = 0.0
    pm, pmin = perf.phase_margin, req.phase_margin_min
    pm_err = (pm - pmin) / pmin * 100 if (pm < pmin and pmin > 0) else 0.0
    return {"settling_time_error": ts_err, "phase_margin_error": pm_err}


def requirements(pm: float, ts: tuple[float, float] | str, sse: float | None = None, gm: float | None = None,
                 overshoot: float | None = None) -> Requirements:
    """:class:`Requirements` from the short names; ``ts`` is ``(min, max)`` or ``"min:max"`` in seconds.

    >>> requirements(60, "0.5:3").describe()
    'closed-loop stable, phase margin >= 60 deg, settling time (2%) between 0.5 s and 3 s'
    """
    pm, ts, sse, gm, overshoot = requirement_arguments(pm, ts, sse, gm, overshoot)
    lo, hi = _ts_window(ts)
    return Requirements(pm, lo, hi, sse, gm, overshoot)


#: The short names of :func:`requirements` and the :class:`Requirements` fields they stand for.
SHORT_NAMES: dict[str, str] = {"pm": "phase_margin_min", "sse": "steadystate_error_max", "gm": "gain_margin_min",
                               "overshoot": "overshoot_max"}

_FIELDS = ("phase_margin_min", "settling_time_min", "settling_time_max", "steadystate_error_max", "gain_margin_min",
           "overshoot_max")


def requirements_from(value: Requirements | Mapping[str, Any] | None = None, **short: Any) -> Requirements | None:
    """:class:`Requirements` from a Requirements, a mapping, or keywords; None when none is given.

    A mapping may use the short names (``pm``, ``ts``, ``sse``, ``gm``, ``overshoot``) or
    the field names (``phase_margin_min``, ...); an unknown or missing name is a
    :class:`~controlagent.errors.RequirementsError` that lists the known ones.

    >>> requirements_from({"pm": 60, "ts": (1, 3)}).settling_time_max
    3
    >>> requirements_from(pm=45, ts="0.5:2").phase_margin_min
    45
    """
    short = {k: v for k, v in short.items() if v is not None}
    if value is not None and short:
        raise RequirementsError(f"give the requirements either as one value or as {', '.join(short)}=..., not both")
    if value is None and not short:
        return None
    if isinstance(value, Requirements):
        return value
    if value is not None and not isinstance(value, Mapping):
        raise RequirementsError("requirements must be a Requirements, a mapping such as {'pm': 60, 'ts': (1, 3)}, "
                                f"or the keywords pm=, ts=; got {type(value).__name__!r}")
    given = dict(value if value is not None else short)
    known = set(SHORT_NAMES) | {"ts"} | set(_FIELDS)
    unknown = sorted(str(k) for k in given if k not in known)
    if unknown:
        raise RequirementsError(f"unknown requirement name(s) {', '.join(map(repr, unknown))}; use pm, ts, sse, gm, "
                                "overshoot (or the Requirements field names)")
    fields = {SHORT_NAMES.get(k, k): v for k, v in given.items() if k != "ts" and v is not None}
    if "ts" in given and given["ts"] is not None:
        if "settling_time_min" in given or "settling_time_max" in given:
            raise RequirementsError("give the settling-time window as ts or as settling_time_min/max, not both")
        fields["settling_time_min"], fields["settling_time_max"] = _ts_window(given["ts"])
    missing = [name for name, f in (("pm", "phase_margin_min"), ("ts", "settling_time_min"),
                                    ("ts", "settling_time_max")) if f not in fields]
    if missing:
        raise RequirementsError(f"requirements need {' and '.join(dict.fromkeys(missing))} "
                                "(e.g. pm=60, ts=(1, 3))")
    return Requirements(**fields)


def _ts_window(ts: Any) -> tuple[float, float]:
    if isinstance(ts, str):
        return parse_ts_window(ts)
    try:
        lo, hi = ts
    except (TypeError, ValueError):
        raise RequirementsError(f"ts must be (min, max) or 'min:max' in seconds, got {ts!r}") from None
    return lo, hi
