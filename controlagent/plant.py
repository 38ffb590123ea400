"""Plants: ``G(s) = num(s)/den(s) * exp(-delay*s)``, parsed safely and classified.

Engineers type plants the way they write them on paper::

    >>> from controlagent.plant import parse_plant
    >>> g = parse_plant("8.79*exp(-0.14s)/(s+4)")
    >>> g.num, g.den, g.delay
    ((8.79,), (1.0, 4.0), 0.14)
    >>> g.agent
    5

Parsing is a small recursive-descent parser over rational functions of ``s``; user text
is never evaluated as code. Errors name the problem and the 1-based column.
"""

from __future__ import annotations

import json
import math
import re
import sys
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from controlagent.errors import PlantError
from controlagent.limits import MAX_COEFF, MAX_DEGREE, MAX_DELAY, MAX_NESTING, MAX_PLANT_TEXT, MIN_COEFF

#: Agent numbers and the plant class each one designs for (``docs/design-loop.md``).
AGENT_CLASSES: dict[int, str] = {
    1: "first-order stable",
    2: "first-order unstable",
    3: "second-order stable",
    4: "second-order unstable",
    5: "first-order with delay",
    6: "higher-order",
}


def _trim(coeffs: np.ndarray) -> np.ndarray:
    """Drop leading (highest-power) zero coefficients, keeping at least one entry."""
    nz = np.flatnonzero(coeffs)
    return coeffs[nz[0]:] if nz.size else coeffs[-1:]


def _check_coeffs(name: str, values: Iterable[Any]) -> np.ndarray:
    """Turn a list of numbers into a float array, rejecting non-numbers and NaN/inf."""
    out = []
    for i, v in enumerate(values):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise PlantError(f"coefficient {name}[{i}] = {str(v)[:40]!r} is not a number")
        try:
            value = float(v)
        except OverflowError:
            raise PlantError(f"coefficient {name}[{i}] is too large to be a float") from None
        if not math.isfinite(value):
            raise PlantError(f"coefficient {name}[{i}] = {value} is not finite")
        out.append(value)
    if not out:
        raise PlantError(f"{name} has no coefficients")
    return np.asarray(out, dtype=float)


class Rational:
    """What a plant and a controller share: ``num(s)/den(s) * exp(-delay s)``, highest power first.

    Subclasses are frozen dataclasses with ``num`` and ``den`` tuples (and a ``delay``);
    this base gives them the frequency response, poles and zeros, a readable form and
    the conversions to python-control and :mod:`scipy.signal`.
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float = 0.0

    @property
    def poles(self) -> np.ndarray:
        """Roots of the denominator."""
        return np.roots(self.den) if len(self.den) > 1 else np.array([], dtype=complex)

    @property
    def zeros(self) -> np.ndarray:
        """Roots of the numerator."""
        return np.roots(self.num) if len(self.num) > 1 else np.array([], dtype=complex)

    def response(self, w: np.ndarray | float) -> np.ndarray:
        """Exact frequency response at ``s = jw``, delay included."""
        jw = 1j * np.asarray(w, dtype=float)
        value = np.polyval(self.num, jw) / np.polyval(self.den, jw)
        return value * np.exp(-jw * self.delay) if self.delay else value

    def _rational(self, pade_order: int | None) -> tuple[np.ndarray, np.ndarray]:
        num, den = np.asarray(self.num, dtype=float), np.asarray(self.den, dtype=float)
        if not self.delay:
            return num, den
        if pade_order is None:
            raise ValueError(f"{self} has a delay of {self.delay:g} s, which a rational transfer function cannot "
                             "hold; pass pade_order=N for a Pade model of it")
        from controlagent.analysis import pade

        pn, pd = pade(self.delay, pade_order)
        return np.polymul(num, pn), np.polymul(den, pd)

    def to_control(self, pade_order: int | None = None) -> Any:
        """A python-control ``TransferFunction`` (a delay needs ``pade_order``: python-control has none).

        >>> g = parse_plant("19.95/(s+0.3897)").to_control()
        >>> type(g).__name__, g.num[0][0].tolist(), g.den[0][0].tolist()
        ('TransferFunction', [19.95], [1.0, 0.3897])
        """
        import control

        return control.tf(*self._rational(pade_order))

    def to_scipy(self, pade_order: int | None = None) -> Any:
        """A :class:`scipy.signal.TransferFunction` (a delay needs ``pade_order``, as in :meth:`to_control`).

        >>> parse_plant("2/(s+1)").to_scipy().den.tolist()
        [1.0, 1.0]
        """
        from scipy import signal

        return signal.TransferFunction(*self._rational(pade_order))

    def __str__(self) -> str:
        text = f"({poly_to_str(self.num)})/({poly_to_str(self.den)})"
        return text + (f"*exp(-{self.delay:g}s)" if self.delay else "")
def check_magnitudes(num: np.ndarray, den: np.ndarray, error: type[Exception]) -> None:
    """Refuse coefficients (denominator monic) outside [MIN_COEFF, MAX_COEFF] in magnitude."""
    for name, values in (("numerator", num), ("denominator", den)):
        mags = np.abs(values[values != 0])
        if mags.size and mags.max() > MAX_COEFF:
            raise error(f"a {name} coefficient is {mags.max():.3g} (denominator monic), above the "
                        f"{MAX_COEFF:g} limit; rescale time or gain")
        if mags.size and mags.min() < MIN_COEFF:
            raise error(f"a {name} coefficient is {mags.min():.3g} (denominator monic), below the "
                        f"{MIN_COEFF:g} limit; drop it or rescale time or gain")


@dataclass(frozen=True)
class Plant(Rational):
    """A SISO plant ``num(s)/den(s) * exp(-delay s)`` with a monic denominator.

    Coefficients are highest power first. Construct with :meth:`from_coeffs` (which
    validates and normalises), :func:`parse_plant`, or :func:`controlagent.as_plant`
    from python-control and scipy systems.

    Examples
    --------
    >>> Plant.from_coeffs([2], [2, 1], delay=0.1)
    Plant(num=(1.0,), den=(1.0, 0.5), delay=0.1)
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float = 0.0

    def __post_init__(self) -> None:
        """Check the invariants :meth:`from_coeffs` establishes, for a Plant built directly."""
        for name in ("num", "den"):
            values = getattr(self, name)
            if not isinstance(values, tuple) or not values:
                raise PlantError(f"Plant.{name} must be a non-empty tuple of numbers; use Plant.from_coeffs")
            for i, v in enumerate(values):
                if isinstance(v, bool) or not isinstance(v, float) or not math.isfinite(v):
                    raise PlantError(f"Plant.{name}[{i}] = {v!r} is not a finite float; use Plant.from_coeffs")
        if len(self.den) < 2 or self.den[0] != 1.0:
            raise PlantError("Plant.den must be monic with degree at least 1; use Plant.from_coeffs")
        if len(self.num) > len(self.den) or self.num[0] == 0.0 and len(self.num) > 1:
            raise PlantError(f"improper or untrimmed plant: numerator {self.num} over denominator {self.den}; "
                             "use Plant.from_coeffs")
        if all(v == 0.0 for v in self.num):
            raise PlantError("the numerator is zero: the plant has no input-output path")
        if len(self.den) - 1 > MAX_DEGREE:
            raise PlantError(f"denominator degree {len(self.den) - 1} is above the limit of {MAX_DEGREE}")
        check_magnitudes(np.asarray(self.num), np.asarray(self.den), PlantError)
        if isinstance(self.delay, bool) or not isinstance(self.delay, (int, float)) \
                or not (math.isfinite(self.delay) and 0 <= self.delay <= MAX_DELAY):
            raise PlantError(f"Plant.delay = {self.delay!r} must be a number of seconds within [0, {MAX_DELAY:g}]")

    @classmethod
    def from_coeffs(cls, num: Sequence[float], den: Sequence[float], delay: float = 0.0) -> "Plant":
        """Validate coefficients, trim leading zeros and scale the denominator to monic."""
        n = _trim(_check_coeffs("num", num))
        d = _trim(_check_coeffs("den", den))
        if not np.any(d):
            raise PlantError("the denominator is zero")
        if not np.any(n):
            raise PlantError("the numerator is zero: the plant has no input-output path")
        if isinstance(delay, (bool, np.bool_)) or not isinstance(delay, (int, float, np.integer, np.floating)):
            raise PlantError(f"delay {str(delay)[:40]!r} is not a number")
        try:
            delay = float(delay)
        except OverflowError:
            raise PlantError("the delay is too large to be a float") from None
        if not math.isfinite(delay):
            raise PlantError(f"delay {delay!r} is not finite")
        if delay < 0:
            raise PlantError(f"negative delay {delay:g} s: a plant cannot respond before its input")
        if delay > MAX_DELAY:
            raise PlantError(f"delay {delay:g} s is longer than the {MAX_DELAY:g} s limit")
        if d.size - 1 > MAX_DEGREE:
            raise PlantError(f"denominator degree {d.size - 1} is above the limit of {MAX_DEGREE}")
        if n.size > d.size:
            raise PlantError(
                f"improper plant: numerator degree {n.size - 1} exceeds denominator degree {d.size - 1}"
            )
        if d.size == 1:
            raise PlantError("the plant is a static gain (denominator degree 0): there are no dynamics to design for")
        lead = d[0]
        n, d = n / lead, d / lead
        if not (np.all(np.isfinite(n)) and np.all(np.isfinite(d))):
            raise PlantError("coefficients overflow when the denominator is made monic")
        check_magnitudes(n, d, PlantError)
        return cls(tuple(float(x) for x in n), tuple(float(x) for x in d), delay)

    @property
    def order(self) -> int:
        """Degree of the denominator."""
        return len(self.den) - 1

    @property
    def is_stable(self) -> bool:
        """True when every open-loop pole lies strictly in the left half-plane."""
        return bool(np.all(self.poles.real < 0))

    @property
    def agent(self) -> int:
        """The task-specific agent (1-6) for this plant (see ``docs/design-loop.md``)."""
        return classify(self)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form: ``{"num": [...], "den": [...], "delay": x}``."""
        return {"num": list(self.num), "den": list(self.den), "delay": self.delay}


def classify(plant: Plant) -> int:
    """Agent number for a plant: order, pole locations and delay decide (``docs/design-loop.md``).

    Second-order plants with delay have no dedicated agent; they go to the general
    higher-order agent (6), whose lead-plus-PI structure covers them.
    """
    if plant.order == 1:
        if plant.delay > 0:
            return 5
        return 1 if plant.poles[0].real < 0 else 2
    if plant.order == 2 and plant.delay == 0:
        return 3 if plant.is_stable else 4
    return 6


def poly_to_str(coeffs: Sequence[float], var: str = "s", digits: int = 6) -> str:
    """Readable polynomial, e.g. ``s^2 + 14.2s + 40`` (coefficients in ``digits`` significant digits)."""
    deg = len(coeffs) - 1
    terms: list[str] = []
    for i, c in enumerate(coeffs):
        p = deg - i
        if c == 0 and deg > 0:
            continue
        mag = abs(c)
        coef = "" if (mag == 1 and p > 0) else f"{mag:.{digits}g}"
        power = "" if p == 0 else (var if p == 1 else f"{var}^{p}")
        body = f"{coef}{power}" or "1"
        sign = "-" if c < 0 else "+"
        terms.append(f"{'-' if sign == '-' else ''}{body}" if not terms else f" {sign} {body}")
    return "".join(terms) or "0"


# --------------------------------------------------------------------------- parsing

_TOKEN = re.compile(
    r"\s*(?:(?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)|(?P<name>[A-Za-z_]+)|(?P<op>\*\*|[-+*/^()]))"
)


@dataclass
class _Tok:
    kind: str  # "num", "name", "op", "end"
    text: str
    col: int  # 1-based column of the token's first character


@dataclass
class _Rat:
    """Intermediate value: a rational function of s times exp(-delay s)."""

    num: np.ndarray
    den: np.ndarray
    delay: float = 0.0

    @classmethod
    def const(cls, c: float) -> "_Rat":
        return cls(np.array([c]), np.array([1.0]))

    def is_const(self) -> bool:
        return _trim(self.num).size == 1 and _trim(self.den).size == 1 and self.delay == 0


def _tokenize(text: str) -> list[_Tok]:
    toks: list[_Tok] = []
    pos = 0
    while pos < len(text):
        if text[pos:].strip() == "":
            break
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            col = pos + 1 + (len(text[pos:]) - len(text[pos:].lstrip()))
            raise PlantError(f"unexpected character {text[col - 1]!r} at column {col}")
        kind = m.lastgroup or "op"
        start = m.start(kind)
        toks.append(_Tok(kind, m.group(kind), start + 1))
        pos = m.end()
    toks.append(_Tok("end", "", len(text) + 1))
    return toks


class _Parser:
    """Recursive descent: expr := term (+|- term)*; term := unary ((*|/)? unary)*;
    unary := (+|-) unary | power; power := atom (^ integer)?;
    atom := number | s | e | (expr) | exp(expr)."""

    def __init__(self, text: str):
        self.text = text
        self.toks = _tokenize(text)
        self.i = 0
        self.open_parens: list[int] = []
        self.depth = 0

    @property
    def tok(self) -> _Tok:
        return self.toks[self.i]

    def advance(self) -> _Tok:
        t = self.toks[self.i]
        self.i += 1
        return t

    def error(self, msg: str, col: int | None = None, detail: str = "") -> PlantError:
        where = col if col is not None else self.tok.col
        text = self.text if len(self.text) <= 80 else self.text[:77] + "..."
        return PlantError(f"{msg} at column {where}{': ' + detail if detail else ''} (in {text!r})")

    def end_col(self) -> int:
        """Column of the last non-blank character (where an unfinished input stops)."""
        return max(1, len(self.text.rstrip()))

    def parse(self) -> _Rat:
        if self.tok.kind == "end":
            raise PlantError("empty plant description")
        value = self.expr()
        if self.tok.kind != "end":
            if self.tok.text == ")":
                raise self.error("unbalanced parenthesis", None, "')' has no matching '('")
            raise self.error(f"unexpected {self.tok.text!r}")
        return value

    def expr(self) -> _Rat:
        value = self.term()
        while self.tok.text in ("+", "-"):
            op = self.advance()
            rhs = self.term()
            value = self.add(value, rhs, op.text == "-", op.col)
        return value

    def starts_factor(self) -> bool:
        t = self.tok
        return t.kind in ("num", "name") or t.text == "("

    def term(self) -> _Rat:
        value = self.unary()
        while True:
            if self.tok.text in ("*", "/"):
                op = self.advance()
                rhs = self.unary()
            elif self.starts_factor():
                op, rhs = _Tok("op", "*", self.tok.col), self.unary()
            else:
                return value
            if op.text == "*":
                value = _Rat(np.polymul(value.num, rhs.num), np.polymul(value.den, rhs.den), value.delay + rhs.delay)
            else:
                if not np.any(rhs.num):
                    raise self.error("division by zero", op.col)
                value = _Rat(np.polymul(value.num, rhs.den), np.polymul(value.den, rhs.num), value.delay - rhs.delay)
            value = self.bounded(_Rat(_trim(value.num), _trim(value.den), value.delay), op.col)

    def nested(self) -> None:
        """Count one level of nesting (a group, a sign, an ``e^``); refuse more than the limit."""
        self.depth += 1
        if self.depth > MAX_NESTING + 1:  # the innermost term counts one
            raise self.error(f"the expression is nested more than {MAX_NESTING} levels deep")

    def bounded(self, value: _Rat, col: int) -> _Rat:
        """``value``, unless a polynomial in it is of a degree above the limit."""
        if max(value.num.size, value.den.size) - 1 > MAX_DEGREE:
            raise self.error(f"a polynomial of degree above {MAX_DEGREE} (the limit)", col)
        return value

    def unary(self) -> _Rat:
        if self.tok.text in ("+", "-"):
            op = self.advance()
            self.nested()
            try:
                value = self.unary()
            finally:
                self.depth -= 1
            return _Rat(-value.num, value.den, value.delay) if op.text == "-" else value
        return self.power()

    def power(self) -> _Rat:
        base = self.atom()
        if self.tok.text in ("^", "**"):
            op = self.advance()
            exp_col = self.tok.col
            sign = 1
            if self.tok.text in ("+", "-"):
                sign = -1 if self.advance().text == "-" else 1
            if self.tok.text == "(":
                exponent = self.atom()
                if not exponent.is_const():
                    raise self.error("exponent must be a constant integer", exp_col)
                n_float = sign * float(_trim(exponent.num)[0] / _trim(exponent.den)[0])
            elif self.tok.kind == "num":
                n_float = sign * float(self.advance().text)
            else:
                raise self.error(f"expected an integer exponent after {op.text!r}")
            if not abs(n_float) <= 64 or n_float != int(n_float):
                raise self.error(f"exponent {n_float:g} is not a small integer", exp_col)
            n = int(n_float)
            num, den = (base.num, base.den) if n >= 0 else (base.den, base.num)
            if n < 0 and not np.any(base.num):
                raise self.error("division by zero", exp_col)
            rn, rd = np.array([1.0]), np.array([1.0])
            for _ in range(abs(n)):
                rn, rd = np.polymul(rn, num), np.polymul(rd, den)
                self.bounded(_Rat(_trim(rn), _trim(rd)), exp_col)
            return _Rat(rn, rd, base.delay * n)
        return base

    def atom(self) -> _Rat:
        self.nested()
        try:
            return self._atom()
        finally:
            self.depth -= 1

    def _atom(self) -> _Rat:
        t = self.tok
        if t.kind == "num":
            self.advance()
            return _Rat.const(float(t.text))
        if t.kind == "name":
            name = t.text.lower()
            self.advance()
            if name == "s":
                return _Rat(np.array([1.0, 0.0]), np.array([1.0]))
            if name == "exp":
                if self.tok.text != "(":
                    raise self.error("expected '(' after exp")
                arg = self.group()
                return self.exponential(arg, t.col)
            if name == "e":
                if self.tok.text in ("^", "**"):
                    self.advance()
                    if self.tok.text in ("+", "-"):
                        arg = self.unary()
                    else:
                        arg = self.atom()
                    return self.exponential(arg, t.col)
                return _Rat.const(math.e)
            raise self.error(f"unknown name {t.text!r} (only s, exp and e are understood)", t.col)
        if t.text == "(":
            return self.group()
        if t.kind == "end":
            if self.open_parens:
                raise self.error("unbalanced parenthesis", self.end_col(),
                                 f"'(' opened at column {self.open_parens[-1]} is never closed")
            raise self.error("the expression ends where a term was expected", self.end_col())
        raise self.error(f"unexpected {t.text!r} where a term was expected")

    def group(self) -> _Rat:
        open_tok = self.advance()
        self.open_parens.append(open_tok.col)
        if self.tok.text == ")":
            raise self.error("empty parentheses")
        value = self.expr()
        if self.tok.text != ")":
            if self.tok.kind == "end":
                raise self.error("unbalanced parenthesis", self.end_col(),
                                 f"'(' opened at column {open_tok.col} is never closed")
            raise self.error(f"expected ')' but found {self.tok.text!r}")
        self.advance()
        self.open_parens.pop()
        return value

    def add(self, a: _Rat, b: _Rat, subtract: bool, col: int) -> _Rat:
        if a.delay != b.delay:
            raise self.error("a delay must multiply the whole transfer function; cannot add terms with different delays", col)
        bn = -b.num if subtract else b.num
        num = np.polyadd(np.polymul(a.num, b.den), np.polymul(bn, a.den))
        return self.bounded(_Rat(_trim(num), _trim(np.polymul(a.den, b.den)), a.delay), col)

    def exponential(self, arg: _Rat, col: int) -> _Rat:
        """exp(c - tau*s): a gain exp(c) times a delay tau; anything else is rejected."""
        n, d = _trim(arg.num), _trim(arg.den)
        if arg.delay != 0 or d.size != 1 or n.size > 2:
            raise self.error("exp() must hold a linear term in s, like exp(-0.5s)", col)
        if n.size == 2:
            slope, const = n[0] / d[0], n[1] / d[0]
        else:
            slope, const = 0.0, n[0] / d[0]
        if const > 700:
            raise self.error("exp() argument overflows", col)
        return _Rat(np.array([math.exp(const)]), np.array([1.0]), -slope)


def _parse_list(text: str, name: str) -> list[float]:
    body = text.strip()
    if body.startswith("[") and body.endswith("]"):
        body = body[1:-1]
    parts = [p for p in re.split(r"[,\s;]+", body.strip()) if p]
    out = []
    for p in parts:
        try:
            if "_" in p:
                raise ValueError(p)
            out.append(float(p))
        except ValueError:
            raise PlantError(f"{name}: {p!r} is not a number") from None
    return out


_KEYED = re.compile(r"(?P<key>num|den|delay|tau)\s*=\s*(?P<val>\[[^\]]*\]|[^\s\[\]]+)", re.IGNORECASE)


def _parse_keyed(text: str) -> Plant:
    fields: dict[str, Any] = {}
    consumed = 0
    for m in _KEYED.finditer(text):
        gap = text[consumed:m.start()]
        if gap.strip(" ,;"):
            raise PlantError(f"unexpected text {gap.strip()!r} at column {consumed + 1 + len(gap) - len(gap.lstrip())}")
        key = m.group("key").lower()
        key = "delay" if key == "tau" else key
        if key in fields:
            raise PlantError(f"{key} given twice at column {m.start() + 1}")
        val = m.group("val")
        if key == "delay":
            try:
                if "_" in val:
                    raise ValueError(val)
                fields[key] = float(val)
            except ValueError:
                raise PlantError(f"delay: {val!r} is not a number at column {m.start('val') + 1}") from None
        else:
            fields[key] = _parse_list(val, key)
        consumed = m.end()
    if text[consumed:].strip(" ,;"):
        raise PlantError(f"unexpected text {text[consumed:].strip()!r} at column {consumed + 1}")
    for key in ("num", "den"):
        if key not in fields:
            raise PlantError(f"missing {key}=[...]")
    return Plant.from_coeffs(fields["num"], fields["den"], fields.get("delay", 0.0))


def plant_from_mapping(obj: Any) -> Plant:
    """Plant from a mapping with ``num``, ``den`` and optional ``delay`` (or ``tau``)."""
    if not isinstance(obj, dict):
        raise PlantError("a JSON plant must be an object with num and den")
    for key in ("num", "den"):
        if key not in obj:
            raise PlantError(f"JSON plant is missing {key!r}")
        if not isinstance(obj[key], list):
            raise PlantError(f"JSON plant {key!r} must be a list of numbers")
    delay = obj.get("delay", obj.get("tau", 0.0))
    return Plant.from_coeffs(obj["num"], obj["den"], 0.0 if delay is None else delay)


def parse_plant(text: str) -> Plant:
    """Parse a plant from an expression, ``num=[..] den=[..] delay=..``, or JSON.

    Examples
    --------
    >>> parse_plant("10/((s+1)(s-2))").den
    (1.0, -1.0, -2.0)
    >>> parse_plant("num=[225] den=[1 14.2 46 40]").agent
    6
    >>> parse_plant('{"num": [1], "den": [1, 2], "delay": 0.1}').delay
    0.1
    """
    if not isinstance(text, str):
        raise PlantError("a plant description must be text")
    stripped = text.strip()
    if not stripped:
        raise PlantError("empty plant description")
    if len(stripped) > MAX_PLANT_TEXT:
        raise PlantError(f"the plant description has {len(stripped)} characters, more than the {MAX_PLANT_TEXT} limit")
    if stripped.startswith("{"):
        try:
            obj = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise PlantError(f"invalid JSON plant: {exc.msg} at column {exc.colno}") from None
        except ValueError as exc:  # an integer longer than Python's int-string limit (4,300 digits)
            raise PlantError(f"invalid JSON plant: {' '.join(str(exc).split())[:120]}") from None
        except RecursionError:
            raise PlantError("invalid JSON plant: nested too deeply") from None
        return plant_from_mapping(obj)
    if _KEYED.match(stripped):
        return _parse_keyed(stripped)
    with np.errstate(all="ignore"):  # an overflow shows up as a non-finite coefficient, refused below
        value = _Parser(text).parse()
    if value.delay < 0:
        raise PlantError(f"negative delay {value.delay:g} s (exp with a positive exponent): a plant cannot respond before its input")
    return Plant.from_coeffs(_trim(value.num), _trim(value.den), round(value.delay, 15))


# --------------------------------------------------------------------------- other libraries' systems

def _denoised(coeffs: Any) -> list[float]:
    """Coefficients of a converted system with round-off residue (below 1e-12 of the largest) set to 0.

    A state-space or zero-pole system turned into a transfer function leaves terms like
    ``8.9e-16`` where the exact coefficient is zero; they are not part of the system.
    """
    values = np.asarray(coeffs, dtype=float)
    scale = float(np.max(np.abs(values))) if values.size else 0.0
    return [0.0 if abs(v) < 1e-12 * scale else float(v) for v in values]


def _exact(coeffs: Any) -> list[float]:
    """The coefficients of a transfer function the caller wrote, unchanged (their limits are checked later)."""
    return [float(v) for v in np.asarray(coeffs, dtype=float)]


def system_coeffs(obj: Any, what: str = "plant") -> tuple[Any, Any, float]:
    """``(num, den, delay)`` of a tuple or a SISO python-control / :mod:`scipy.signal` system.

    Only objects of libraries the caller has already imported are recognised, so this
    module imports neither. Raises :class:`TypeError` for anything else and
    :class:`ValueError` for MIMO or discrete-time systems.
    """
    if isinstance(obj, (tuple, list)):
        if len(obj) not in (2, 3):
            raise TypeError(f"a {what} given as a tuple must be (num, den) or (num, den, delay), got {len(obj)} items")
        num, den = (np.atleast_1d(np.asarray(c, dtype=object)) for c in obj[:2])
        if num.ndim != 1 or den.ndim != 1:
            raise ValueError(f"{what} coefficients must be flat lists of numbers (a MIMO system is not supported)")
        return list(num), list(den), obj[2] if len(obj) == 3 else 0.0
    control = sys.modules.get("control")
    if control is not None and isinstance(obj, control.LTI):
        if obj.ninputs != 1 or obj.noutputs != 1:
            raise ValueError(f"the {what} is MIMO ({obj.noutputs} outputs, {obj.ninputs} inputs); give a SISO system")
        if obj.isdtime(strict=True):
            raise ValueError(f"the {what} is a discrete-time system (dt={obj.dt}); give a continuous-time one")
        if isinstance(obj, control.TransferFunction):  # coefficients as given, every one kept
            return _exact(obj.num[0][0]), _exact(obj.den[0][0]), 0.0
        obj = control.tf(obj)  # a conversion: its round-off residue is not part of the system
        return _denoised(obj.num[0][0]), _denoised(obj.den[0][0]), 0.0
    signal = sys.modules.get("scipy.signal")
    if signal is not None and isinstance(obj, (signal.lti, signal.dlti)):
        if isinstance(obj, signal.dlti):
            raise ValueError(f"the {what} is a discrete-time scipy system (dt={obj.dt}); give a continuous-time one")
        tf = obj.to_tf()
        if np.ndim(tf.num) != 1 or np.ndim(tf.den) != 1:
            raise ValueError(f"the {what} has several outputs or inputs; give a SISO system")
        clean = _exact if isinstance(obj, signal.TransferFunction) else _denoised
        return clean(tf.num), clean(tf.den), 0.0
    raise TypeError(f"cannot make a {what} from an object of type {type(obj).__name__!r}: give text like '1/(s+1)', (num, den), "
                    "(num, den, delay), a python-control TransferFunction or a scipy.signal lti")


def as_plant(obj: Any, delay: float | None = None) -> Plant:
    """A :class:`Plant` from text, ``(num, den[, delay])``, or a python-control / scipy system.

    Parameters
    ----------
    obj : str, tuple, Plant, control.TransferFunction, control.StateSpace or scipy.signal.lti
        A SISO continuous-time system.
    delay : float, optional
        Input delay in seconds, for systems that cannot hold one (python-control, scipy).

    Examples
    --------
    >>> import control as ct
    >>> as_plant(ct.tf([8.79], [1, 4]), delay=0.14).agent
    5
    >>> as_plant(([1], [1, 2], 0.5))
    Plant(num=(1.0,), den=(1.0, 2.0), delay=0.5)
    >>> try:
    ...     as_plant(ct.tf([[[1]], [[2]]], [[[1, 1]], [[1, 2]]]))
    ... except ValueError as exc:
    ...     print(exc)
    the plant is MIMO (2 outputs, 1 inputs); give a SISO system
    """
    if isinstance(obj, Plant):
        plant = obj
    elif isinstance(obj, str):
        plant = parse_plant(obj)
    else:
        try:
            plant = Plant.from_coeffs(*system_coeffs(obj, "plant"))
        except ValueError as exc:
            raise PlantError(str(exc)) from None
    if delay is None:
        return plant
    if plant.delay:
        raise PlantError(f"the plant already has a delay of {plant.delay:g} s; do not also pass delay={delay!r}")
    return Plant.from_coeffs(plant.num, plant.den, delay)
