"""The frequency domain of a loop ``L = G K``: gain and phase crossovers and the margins.

Gain crossovers are the positive real roots of ``|N(jw)|^2 - |D(jw)|^2`` (a polynomial,
so none is missed near a lightly damped resonance; a grid scan cross-checks); phase
crossovers of a rational loop are the roots of ``Im(N(jw) conj(D(jw)))``. With a delay
the phase is ``arg L - w tau`` exactly (:class:`LoopPhase`), and its crossings of -180 deg
(mod 360) are bracketed on the continuous phase and solved with Brent's method.
:func:`controlagent.control.evaluator.measure` reports what :func:`margins` finds.
"""

from __future__ import annotations

import cmath
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controlagent.errors import EvaluationError
from controlagent.catalog.limits import MAX_DELAY_TURNS
from controlagent.control.rational import lpad, trim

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

    @functools.cached_property
    def zeros(self) -> np.ndarray:
        """The roots of ``num`` (found once: every search of the margins reads them)."""
        return _roots(self.num).astype(complex)

    @functools.cached_property
    def poles(self) -> np.ndarray:
        """The roots of ``den``."""
        return _roots(self.den).astype(complex)

    def resp(self, w: float) -> complex:
        jw = 1j * w
        v = _horner(self._n, jw) / _horner(self._d, jw)  # type: ignore[attr-defined]
        return v * cmath.exp(-jw * self.delay) if self.delay else v

    def resp_vec(self, w: np.ndarray) -> np.ndarray:
        jw = 1j * w
        v = np.polyval(self.num, jw) / np.polyval(self.den, jw)
        return v * np.exp(-jw * self.delay) if self.delay else v


def _roots(p: np.ndarray) -> np.ndarray:
    p = trim(np.asarray(p, float))
    return np.roots(p) if p.size > 1 else np.zeros(0, complex)


def _asymptote_crossings(loop: Loop) -> list[float]:
    """Where the low- and high-frequency asymptotes ``c w^-r`` of ``|L(jw)|`` reach 1."""
    num, den = trim(np.asarray(loop.num, float)), trim(np.asarray(loop.den, float))
    out = []
    i, j = np.flatnonzero(num[::-1]), np.flatnonzero(den[::-1])  # lowest powers present
    if i.size and j.size:
        r, c = int(j[0] - i[0]), abs(num[::-1][i[0]] / den[::-1][j[0]])
        if r != 0 and c > 0:
            out.append(c ** (1.0 / r))
    r, c = den.size - num.size, abs(num[0] / den[0])
    if r != 0 and c > 0:
        out.append(c ** (1.0 / r))
    return out


def _freq_scale(loop: Loop, extra: list[float]) -> tuple[float, float, float]:
    """Characteristic frequency and a [lo, hi] range outside which ``L`` follows its asymptotes.

    The range reaches three decades beyond every pole, zero and asymptote crossing, so no
    crossover lies outside it.
    """
    roots = np.concatenate([loop.zeros, loop.poles])
    mags = [float(m) for m in np.abs(roots) if m > 0] + [w for w in extra if w > 0]
    if loop.delay:
        mags.append(1.0 / loop.delay)
    mags = [m for m in mags if math.isfinite(m) and m > 0] or [1.0]
    w0 = math.exp(sum(math.log(m) for m in mags) / len(mags))  # scales the polynomial candidates
    ends = mags + [m for m in _asymptote_crossings(loop) if math.isfinite(m) and m > 0]
    return w0, max(min(ends) / 1e3, 1e-150), min(max(ends) * 1e3, 1e150)


def frequency_grid(loop: Loop, lo: float, hi: float) -> np.ndarray:
    """A log grid over ``[lo, hi]`` (40 points a decade), dense around every lightly damped
    pole and zero (within a few damping widths of it), so neither of the two crossings a
    resonance can cause is stepped over."""
    pieces = [np.geomspace(lo, hi, int(40 * math.log10(hi / lo)) + 2)]
    side = np.concatenate([[0.0], np.geomspace(1e-3, 40.0, 60)])
    for r in np.concatenate([loop.zeros, loop.poles]):
        wd, sigma = abs(r.imag), abs(r.real)
        if wd > 0 and sigma < 0.5 * abs(r):
            width = max(sigma, 1e-9 * wd)
            pieces += [wd + width * side, wd - width * side]
    grid = np.concatenate(pieces)
    return np.unique(grid[(grid >= lo) & (grid <= hi)])


def _sign_changes(f, grid: np.ndarray, vals: np.ndarray) -> list[float]:
    """Roots of ``f`` bracketed by sign changes of its values on the grid (Brent's method)."""
    out = [float(w) for w in grid[vals == 0]]
    for i in np.flatnonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0):
        out.append(brentq(f, grid[i], grid[i + 1], xtol=1e-14 * grid[i], rtol=1e-13))
    return out


def gain_crossovers(loop: Loop, w0: float, lo: float, hi: float) -> list[float]:
    """Every positive w with |L(jw)| = 1 (delay does not change |L|).

    Sign changes of ``log |L|`` on :func:`frequency_grid`, solved by Brent's method, and
    the positive roots of ``|N(jw)|^2 - |D(jw)|^2`` (which also find a tangency), each
    polished and checked on the exact ``|L|``.
    """
    n, d = _jw_poly(loop.num, w0), _jw_poly(loop.den, w0)
    nn, dd = np.convolve(n, np.conj(n)).real, np.convolve(d, np.conj(d)).real
    size = max(nn.size, dd.size)
    p = lpad(nn, size) - lpad(dd, size)
    cands = [x * w0 for x in _real_positive_roots(p)]

    def f(w: float) -> float:
        return math.log(abs(loop.resp(w)))

    grid = frequency_grid(loop, lo, hi)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        mags = np.abs(loop.resp_vec(grid))
        vals = np.where(np.isfinite(mags) & (mags > 0), np.log(np.where(mags > 0, mags, 1.0)),
                        np.where(mags > 0, 1.0, -1.0))
    polished = [w for w in (_polish(f, w, lo / 10, hi * 10) for w in cands) if _near_one(loop, w)]
    return _dedupe(_sign_changes(f, grid, vals) + polished)


def _near_one(loop: Loop, w: float) -> bool:
    mag = abs(loop.resp(w))
    return bool(mag > 0 and math.isfinite(mag) and abs(math.log(mag)) < 1e-6)


class LoopPhase:
    """Continuous (unwrapped) phase of L(jw) in rad for w > 0, built factor by factor.

    A left-half-plane root contributes ``arg(jw - r)``, a right-half-plane root
    ``arg(r - jw) + pi``; both are continuous in w, so only roots on the imaginary axis
    make the phase jump, as they really do.
    """

    def __init__(self, loop: Loop):
        zeros, poles = loop.zeros, loop.poles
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
    """Every positive w where arg L(jw) = -180 deg (mod 360).

    The continuous phase (:class:`LoopPhase`) on :func:`frequency_grid`, with a delay also
    on a linear grid of at most 45 deg of delay phase a step; each crossing of an odd
    multiple of 180 deg is solved by Brent's method.
    """
    if loop.delay:
        hi = max(hi, 8 * math.pi / loop.delay)
        n_lin = int(min(20_000, math.ceil(hi * loop.delay / (math.pi / 4)))) + 2
        grid = np.unique(np.concatenate([frequency_grid(loop, lo, hi), np.linspace(lo, hi, n_lin)]))
    else:
        grid = frequency_grid(loop, lo, hi)
    phase = LoopPhase(loop)
    turns = (phase.vec(grid) + np.pi) / (2 * np.pi)
    found: list[float] = []
    first = np.ceil(np.minimum(turns[:-1], turns[1:]))
    last = np.floor(np.maximum(turns[:-1], turns[1:]))
    for i in np.flatnonzero(last >= first):
        a, b = turns[i], turns[i + 1]
        for m in range(int(first[i]), int(last[i]) + 1):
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
