"""The frequency domain of a loop ``L = G K``: gain and phase crossovers and the margins.

Gain crossovers are the positive real roots of ``|N(jw)|^2 - |D(jw)|^2`` (a polynomial,
so none is missed near a lightly damped resonance; a grid scan cross-checks); phase
crossovers of a rational loop are the roots of ``Im(N(jw) conj(D(jw)))``. With a delay
the phase is ``arg L - w tau`` exactly (:class:`LoopPhase`), and its crossings of -180 deg
(mod 360) are bracketed on the continuous phase and solved with Brent's method.
:func:`controlagent.analysis.evaluate` reports what :func:`margins` finds.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controlagent.errors import EvaluationError
from controlagent.limits import MAX_DELAY_TURNS
from controlagent.rational import lpad, trim

_INF = float("inf")


def brentq(f: Any, a: float, b: float, **options: Any) -> float:
    """:func:`scipy.optimize.brentq`, imported on first use: importing this module loads no
    second BLAS library into the user's process (scipy ships its own)."""
    from scipy.optimize import brentq as solve

    return solve(f, a, b, **options)


def _jw_poly(p: np.ndarray, scale: float) -> np.ndarray:
    """Coefficients (highest first) of ``p(j scale x)`` as a complex polynomial in x."""
    deg = len(p) - 1
    powers = np.arange(deg, -1, -1)
    return p * (1j * scale) ** powers


def _real_positive_roots(poly: np.ndarray, rtol: float = 1e-3) -> np.ndarray:
    """Candidate positive real roots (loosely: callers polish and verify each one)."""
    poly = np.asarray(poly, dtype=float)
    scale = np.max(np.abs(poly)) if poly.size else 0.0
    if scale == 0:
        return np.array([])
    poly = trim(np.where(np.abs(poly) < 1e-13 * scale, 0.0, poly))
    if poly.size < 2:
        return np.array([])
    r = np.roots(poly)
    keep = (np.abs(r.imag) <= rtol * np.abs(r)) & (r.real > 0)
    return np.sort(r.real[keep])


def _polish(f, x: float, lo: float, hi: float) -> float:
    """Refine a root estimate of scalar f by secant steps; keep x if they do not converge."""
    x0, x1 = x, x * (1 + 1e-7)
    f0, f1 = f(x0), f(x1)
    for _ in range(12):
        if f1 == f0:
            break
        x2 = x1 - f1 * (x1 - x0) / (f1 - f0)
        if not (lo < x2 < hi):
            return x
        x0, f0, x1 = x1, f1, x2
        f1 = f(x1)
        if abs(x1 - x0) <= 1e-14 * abs(x1):
            break
    return x1 if abs(f1) <= abs(f(x)) else x


def _horner(coeffs: list[float], x: complex) -> complex:
    acc = 0j
    for c in coeffs:
        acc = acc * x + c
    return acc


@dataclass(frozen=True)
class Loop:
    """The open loop ``L(s) = G(s) K(s) exp(-delay s)`` the margin searches evaluate (scalar Horner on lists)."""

    num: np.ndarray
    den: np.ndarray
    delay: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "_n", [float(c) for c in self.num])
        object.__setattr__(self, "_d", [float(c) for c in self.den])

    def resp(self, w: float) -> complex:
        jw = 1j * w
        v = _horner(self._n, jw) / _horner(self._d, jw)  # type: ignore[attr-defined]
        return v * cmath.exp(-jw * self.delay) if self.delay else v

    def resp_vec(self, w: np.ndarray) -> np.ndarray:
        jw = 1j * w
        v = np.polyval(self.num, jw) / np.polyval(self.den, jw)
        return v * np.exp(-jw * self.delay) if self.delay else v


def _root_scale(p: np.ndarray) -> list[float]:
    """Geometric mean of the nonzero roots' magnitudes, from the coefficients alone."""
    nz = np.flatnonzero(p)
    if nz.size < 2:
        return []
    deg = int(nz[-1] - nz[0])
    return [abs(p[nz[-1]] / p[nz[0]]) ** (1.0 / deg)]


def _freq_scale(loop: Loop, extra: list[float]) -> tuple[float, float, float]:
    """Characteristic frequency and a generous [lo, hi] scan range for the loop."""
    mags = _root_scale(loop.num) + _root_scale(loop.den) + [w for w in extra if w > 0]
    if loop.delay:
        mags.append(1.0 / loop.delay)
    if not mags:
        mags = [1.0]
    w0 = math.exp(sum(math.log(m) for m in mags) / len(mags))
    return w0, min(mags) / 1e4, max(mags) * 1e4


def gain_crossovers(loop: Loop, w0: float, lo: float, hi: float) -> list[float]:
    """Every positive w with |L(jw)| = 1 (delay does not change |L|)."""
    n, d = _jw_poly(loop.num, w0), _jw_poly(loop.den, w0)
    nn, dd = np.convolve(n, np.conj(n)).real, np.convolve(d, np.conj(d)).real
    size = max(nn.size, dd.size)
    p = lpad(nn, size) - lpad(dd, size)
    cands = [x * w0 for x in _real_positive_roots(p)]

    def f(w: float) -> float:
        return math.log(abs(loop.resp(w)))

    found = _dedupe([w for w in (_polish(f, w, lo / 10, hi * 10) for w in cands) if abs(f(w)) < 1e-6])
    return _scan_if_inconsistent(f, found, lo, hi)


def _scan_if_inconsistent(f, found: list[float], lo: float, hi: float) -> list[float]:
    """Cheap guard on the polynomial roots: the sign change of f between the scan ends
    must match the parity of the roots found; if not, scan a log grid for brackets."""
    a, b = min([lo, *found]) / 10, max([hi, *found]) * 10
    fa, fb = f(a), f(b)
    if (len(found) % 2 == 1) == (fa * fb < 0):
        return found
    grid = np.geomspace(a, b, 400)
    vals = np.array([f(w) for w in grid])
    extra = list(found) + [float(w) for w in grid[vals == 0]]
    for i in np.flatnonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0):
        lo_i, hi_i = grid[i], grid[i + 1]
        if not any(lo_i <= w <= hi_i for w in found):
            extra.append(brentq(f, lo_i, hi_i, xtol=1e-14 * lo_i, rtol=1e-13))
    return _dedupe(extra)


class LoopPhase:
    """Continuous (unwrapped) phase of L(jw) in rad for w > 0, built factor by factor.

    A left-half-plane root contributes ``arg(jw - r)``, a right-half-plane root
    ``arg(r - jw) + pi``; both are continuous in w, so only roots on the imaginary axis
    make the phase jump, as they really do.
    """

    def __init__(self, loop: Loop):
        zeros = np.roots(loop.num) if len(loop.num) > 1 else np.array([], dtype=complex)
        poles = np.roots(loop.den) if len(loop.den) > 1 else np.array([], dtype=complex)
        self.roots = np.concatenate([zeros, poles]).astype(complex)
        self.signs = np.concatenate([np.ones(zeros.size), -np.ones(poles.size)])
        self.lhp = self.roots.real <= 0
        self.offset = 0.0 if loop.num[0] / loop.den[0] > 0 else -math.pi
        self.delay = loop.delay
        self._items = list(zip(self.roots.tolist(), self.signs.tolist(), self.lhp.tolist()))

    def vec(self, w: np.ndarray) -> np.ndarray:
        jw = 1j * w[:, None]
        r = self.roots[None, :]
        ph = np.where(self.lhp, np.angle(jw - r), np.angle(r - jw) + np.pi)
        return self.offset + ph @ self.signs - w * self.delay

    def at(self, w: float) -> float:
        jw = 1j * w
        acc = self.offset - w * self.delay
        for r, s, lhp in self._items:
            acc += s * (cmath.phase(jw - r) if lhp else cmath.phase(r - jw) + math.pi)
        return acc


def phase_crossovers(loop: Loop, w0: float, lo: float, hi: float) -> list[float]:
    """Every positive w where arg L(jw) = -180 deg (mod 360)."""
    if not loop.delay:
        n, d = _jw_poly(loop.num, w0), _jw_poly(loop.den, w0)
        q = np.convolve(n, np.conj(d)).imag
        cands = [x * w0 for x in _real_positive_roots(q)]

        def im(w: float) -> float:
            v = loop.resp(w)
            return v.imag / max(abs(v), 1e-300)

        found = _dedupe([w for w in (_polish(im, w, lo / 10, hi * 10) for w in cands) if abs(im(w)) < 1e-6])
        found = _scan_if_inconsistent(im, found, lo, hi)
        return [w for w in found if loop.resp(w).real < 0]
    hi = max(hi, 8 * math.pi / loop.delay)
    n_lin = int(min(20_000, math.ceil(hi * loop.delay / (math.pi / 4)))) + 2
    grid = np.unique(np.concatenate([np.geomspace(lo, hi, 400), np.linspace(lo, hi, n_lin)]))
    phase = LoopPhase(loop)
    turns = (phase.vec(grid) + np.pi) / (2 * np.pi)
    found: list[float] = []
    for i in range(len(grid) - 1):
        a, b = turns[i], turns[i + 1]
        for m in range(math.ceil(min(a, b)), math.floor(max(a, b)) + 1):
            if m == a or m == b:
                if m == a:
                    found.append(float(grid[i]))
                continue
            def g(w: float, m: int = m) -> float:
                return (phase.at(w) + math.pi) / (2 * math.pi) - m
            found.append(brentq(g, grid[i], grid[i + 1], xtol=1e-14 * grid[i], rtol=1e-13))
    return _dedupe(found)


def _check_delay_turns(w_tau: float, what: str) -> None:
    """Refuse a delay x frequency product whose phase wraps more than MAX_DELAY_TURNS times.

    This also bounds the exact stability count: the delay only turns the phase of
    ``den + num e^{-s tau}`` where the loop gain is near 1 or above, below the range checked.
    """
    turns = w_tau / (2 * math.pi)
    if not turns <= MAX_DELAY_TURNS:
        raise EvaluationError(f"the delay turns the phase {turns:.3g} times over the range that {what} needs, "
                              f"more than the {MAX_DELAY_TURNS} the evaluator follows; the loop is far too fast "
                              "for its delay")


def _dedupe(ws: list[float], rtol: float = 1e-7) -> list[float]:
    out: list[float] = []
    for w in sorted(ws):
        if not out or w - out[-1] > rtol * w:
            out.append(float(w))
    return out


def _wrap_pm(phase_deg: float) -> float:
    """180 + phase wrapped into [-180, 180): python-control's margin convention."""
    return (phase_deg % 360.0) - 180.0


def margins(loop: Loop, extra_freqs: list[float] | None = None) -> dict[str, Any]:
    """Phase and gain margins with every crossover, from the exact frequency response."""
    w0, lo, hi = _freq_scale(loop, extra_freqs or [])
    wcs = gain_crossovers(loop, w0, lo, hi)
    pms = [_wrap_pm(math.degrees(cmath.phase(loop.resp(w)))) for w in wcs]
    if pms:
        i = min(range(len(pms)), key=lambda k: abs(pms[k]))
        pm, wc = pms[i], wcs[i]
    else:
        pm, wc = _INF, None
    if loop.delay:
        hi = max(10 * max(wcs, default=w0), 10 * w0)
        # Follow the delay's phase up to ten times the last gain crossover, and further
        # (towards the plant's own frequencies) only as far as MAX_DELAY_TURNS reaches.
        _check_delay_turns(10 * max(wcs, default=0.0) * loop.delay, "ten times the gain crossover")
        hi = min(hi, max(10 * max(wcs, default=0.0), MAX_DELAY_TURNS * 2 * math.pi / loop.delay))
    wpcs = phase_crossovers(loop, w0, lo, hi)
    gm, wpc, gm_low = _INF, None, -_INF
    for w in wpcs:
        mag = abs(loop.resp(w))
        if mag == 0:
            continue
        db = -20 * math.log10(mag)
        if mag < 1 and db < gm:
            gm, wpc = db, w
        elif mag > 1 and db > gm_low:
            gm_low = db
    return {"phase_margin": pm, "gain_crossover": wc, "gain_margin": gm, "phase_crossover": wpc,
            "gain_margin_lower": gm_low, "gain_crossovers": tuple(wcs), "phase_margins": tuple(pms),
            "phase_crossovers": tuple(wpcs)}
