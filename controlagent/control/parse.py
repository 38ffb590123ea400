"""The plant-text parser: a small recursive descent over rational functions of ``s``.

User text is never evaluated as code. :class:`Parser` reads expressions such as
``8.79*exp(-0.14s)/(s+4)`` into a rational value times a delay; :func:`parse_keyed`
reads ``num=[..] den=[..] delay=..``. Errors name the problem and the 1-based column.
:func:`controlagent.control.plant.parse_plant` turns either into a :class:`~controlagent.control.plant.Plant`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from controlagent.errors import PlantError
from controlagent.catalog.limits import MAX_DEGREE, MAX_NESTING
from controlagent.control.rational import trim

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
        return trim(self.num).size == 1 and trim(self.den).size == 1 and self.delay == 0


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


class Parser:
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
            value = self.bounded(_Rat(trim(value.num), trim(value.den), value.delay), op.col)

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
                n_float = sign * float(trim(exponent.num)[0] / trim(exponent.den)[0])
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
                self.bounded(_Rat(trim(rn), trim(rd)), exp_col)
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
        return self.bounded(_Rat(trim(num), trim(np.polymul(a.den, b.den)), a.delay), col)

    def exponential(self, arg: _Rat, col: int) -> _Rat:
        """exp(c - tau*s): a gain exp(c) times a delay tau; anything else is rejected."""
        n, d = trim(arg.num), trim(arg.den)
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


def is_keyed(text: str) -> bool:
    """Whether ``text`` starts like ``num=[..] den=[..]`` (the keyed form :func:`parse_keyed` reads)."""
    return _KEYED.match(text) is not None


def parse_keyed(text: str) -> tuple[list[float], list[float], float]:
    """``(num, den, delay)`` of ``num=[..] den=[..] delay=..`` (``tau`` for ``delay``; the delay defaults to 0)."""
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
    return fields["num"], fields["den"], fields.get("delay", 0.0)
