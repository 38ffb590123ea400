"""Turn a supported JSON schema into a bounded GBNF grammar for llama.cpp.

llama-cpp-python has its own converter (``LlamaGrammar.from_json_schema``), but it lets
numbers carry up to 16 integral digits, 16 decimals and a 16-digit exponent, and leaves
strings without ``maxLength`` unbounded. A small model stuck in a loop then writes
digits or characters until ``max_tokens``. This grammar bounds every value:

* numbers have no exponent, at most :data:`FRACTION_DIGITS` decimals and as many integral
  digits as the schema's ``minimum``/``maximum`` allow (else :data:`INTEGRAL_DIGITS`);
  a sign only when the minimum is negative or absent; an integer with a small range
  (up to :data:`ENUMERATED_INTEGERS` values) is one of its allowed values exactly;
* strings stop at ``maxLength`` (else :data:`STRING_CAP` characters);
* arrays stop at ``maxItems`` (else :data:`ARRAY_CAP` items);
* whitespace between tokens is at most one space.

The grammar only bounds the shape; :func:`controlagent.llm.schema.validate` still checks
ranges, because a grammar cannot express ``maximum: 2.5`` exactly.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

from controlagent.llm.schema import JsonSchema, check_schema

INTEGRAL_DIGITS = 12
FRACTION_DIGITS = 8
STRING_CAP = 2000
ARRAY_CAP = 64
ENUMERATED_INTEGERS = 32

_CHAR = r'[^"\\\x7F\x00-\x1F] | "\\" (["\\/bfnrt] | "u" [0-9a-fA-F]{4})'


def schema_to_gbnf(schema: JsonSchema) -> str:
    """Return a GBNF grammar (root rule ``root``) accepting JSON that fits `schema`'s shape.

    Properties are written in the order the schema lists them (required ones first), so
    a schema can make the model reason in a text field before it commits to a value.
    """
    return _cached_gbnf(json.dumps(schema))


@lru_cache(maxsize=64)
def _cached_gbnf(schema_json: str) -> str:
    schema = json.loads(schema_json)
    check_schema(schema)
    builder = _GrammarBuilder()
    builder.rules["root"] = builder.value(schema, "root")
    return "\n".join(f"{name} ::= {body}" for name, body in builder.rules.items()) + "\n"


class _GrammarBuilder:
    """Accumulates named GBNF rules while walking a schema."""

    def __init__(self) -> None:
        self.rules: dict[str, str] = {"ws": '" "?', "char": _CHAR}

    def add(self, name: str, body: str) -> str:
        """Register `body` under a unique rule name derived from `name` and return it."""
        base = re.sub(r"[^a-zA-Z0-9-]+", "-", name).strip("-") or "r"
        candidate, n = base, 1
        while candidate in self.rules or candidate == "root":
            n += 1
            candidate = f"{base}-{n}"
        self.rules[candidate] = body
        return candidate

    def value(self, schema: Mapping[str, Any], name: str) -> str:
        """Return a rule body for one value of `schema`."""
        kind = schema["type"]
        if kind == "object":
            return self._object(schema, name)
        if kind == "array":
            return self._array(schema, name)
        if kind == "string":
            return self._string(schema)
        if kind in ("number", "integer"):
            return self._number(schema, integer=kind == "integer")
        return '("true" | "false") ws'

    def _object(self, schema: Mapping[str, Any], name: str) -> str:
        properties: Mapping[str, Any] = schema.get("properties", {})
        required = [key for key in properties if key in schema.get("required", [])]
        optional = [key for key in properties if key not in required]
        pair = {
            key: self.add(f"{name}-{key}", f'{_literal(json.dumps(key))} ws ":" ws {self.value(sub, f"{name}-{key}")}')
            for key, sub in properties.items()
        }

        def tail(keys: list[str]) -> str:
            return " ".join(f'("," ws {pair[key]})?' for key in keys)

        if required:
            body = ' "," ws '.join(pair[key] for key in required)
            if optional:
                body += " " + tail(optional)
        elif optional:
            choices = [f"{pair[key]} {tail(optional[i + 1 :])}".strip() for i, key in enumerate(optional)]
            body = "(" + " | ".join(choices) + ")?"
        else:
            body = ""
        return f'"{{" ws {body} "}}" ws'

    def _array(self, schema: Mapping[str, Any], name: str) -> str:
        low = schema.get("minItems", 0)
        high = schema.get("maxItems", max(ARRAY_CAP, low))
        if high == 0:
            return '"[" ws "]" ws'
        item = self.add(f"{name}-item", self.value(schema["items"], f"{name}-item"))
        more = _repeat(f'("," ws {item})', max(low - 1, 0), high - 1)
        items = f"{item} {more}".strip()
        return f'"[" ws {items if low > 0 else f"({items})?"} "]" ws'

    def _string(self, schema: Mapping[str, Any]) -> str:
        if "enum" in schema:
            return "(" + " | ".join(_literal(json.dumps(v)) for v in schema["enum"]) + ") ws"
        low = schema.get("minLength", 0)
        high = schema.get("maxLength", max(STRING_CAP, low))
        return f'"\\"" {_repeat("char", low, high)} "\\"" ws'

    def _number(self, schema: Mapping[str, Any], *, integer: bool) -> str:
        low, high = schema.get("minimum"), schema.get("maximum")
        if integer and low is not None and high is not None and high - low <= ENUMERATED_INTEGERS:
            choices = range(math.ceil(low), math.floor(high) + 1)
            return "(" + " | ".join(_literal(str(v)) for v in choices) + ") ws"
        sign = "" if low is not None and low >= 0 else '"-"? '
        digits = INTEGRAL_DIGITS
        if low is not None and high is not None:
            digits = min(INTEGRAL_DIGITS, len(str(int(max(abs(low), abs(high))))))
        integral = _integral(digits)
        fraction = "" if integer else f' ("." [0-9]{{1,{FRACTION_DIGITS}}})?'
        return f"{sign}{integral}{fraction} ws"


def _integral(digits: int) -> str:
    """An integer part without leading zeros and at most `digits` digits."""
    return "[0-9]" if digits <= 1 else f'("0" | [1-9] [0-9]{{0,{digits - 1}}})'


def _repeat(element: str, low: int, high: int) -> str:
    """`element` repeated between `low` and `high` times, in GBNF's brace syntax."""
    if high <= 0:
        return ""
    if low == high:
        return f"{element}{{{low}}}"
    return f"{element}{{{low},{high}}}"


def _literal(text: str) -> str:
    """A GBNF string literal matching `text` exactly."""
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\r", "\\r")
    return f'"{escaped}"'
