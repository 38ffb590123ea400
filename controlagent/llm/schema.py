"""A small JSON-schema subset: checking a schema, validating an answer, parsing model text.

The design agents ask for answers shaped like
``{"design": "...", "parameter": [1.0, 2.0]}``. We support exactly the keywords those
answers need, so that the validator here and the decoding grammar in
:mod:`controlagent.llm.grammar` agree on every schema they accept:

* ``object``: ``properties``, ``required``, ``additionalProperties`` (``false`` only);
* ``string``: ``minLength``, ``maxLength``, ``enum``;
* ``number`` / ``integer``: ``minimum``, ``maximum``;
* ``array``: ``items``, ``minItems``, ``maxItems``;
* ``boolean``.

Annotations (``title``, ``description``, ``default``, ``examples``, ``$schema``) are
allowed and ignored. Any other keyword is a :class:`SchemaError` at call time, not a
silently unchecked constraint.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from controlagent.llm.errors import SchemaError
from controlagent.arguments import finite_number

JsonSchema = Mapping[str, Any]

_ANNOTATIONS = frozenset({"title", "description", "default", "examples", "$schema"})
_KEYWORDS: dict[str, frozenset[str]] = {
    "object": frozenset({"type", "properties", "required", "additionalProperties"}),
    "string": frozenset({"type", "minLength", "maxLength", "enum"}),
    "number": frozenset({"type", "minimum", "maximum"}),
    "integer": frozenset({"type", "minimum", "maximum"}),
    "array": frozenset({"type", "items", "minItems", "maxItems"}),
    "boolean": frozenset({"type"}),
}


def check_schema(schema: JsonSchema, path: str = "$") -> None:
    """Raise :class:`SchemaError` unless `schema` uses only the supported subset.

    Parameters
    ----------
    schema
        The schema to check.
    path
        Where this sub-schema sits, for the error message.
    """
    if not isinstance(schema, Mapping):
        raise SchemaError(f"{path}: a schema must be a JSON object, got {type(schema).__name__}")
    kind = schema.get("type")
    if kind not in _KEYWORDS:
        raise SchemaError(f"{path}: unsupported or missing 'type' {kind!r}; use one of {sorted(_KEYWORDS)}")
    unknown = set(schema) - _KEYWORDS[kind] - _ANNOTATIONS
    if unknown:
        raise SchemaError(f"{path}: keywords {sorted(unknown)} are not supported for type {kind!r}")
    if kind == "object":
        properties = schema.get("properties", {})
        if not isinstance(properties, Mapping):
            raise SchemaError(f"{path}.properties must be an object")
        required = schema.get("required", [])
        if not isinstance(required, list) or any(name not in properties for name in required):
            raise SchemaError(f"{path}.required must list names defined in properties")
        if schema.get("additionalProperties", False) is not False:
            raise SchemaError(f"{path}: only additionalProperties=false is supported")
        for name, sub in properties.items():
            check_schema(sub, f"{path}.{name}")
    elif kind == "array":
        if "items" not in schema:
            raise SchemaError(f"{path}: an array schema needs 'items'")
        check_schema(schema["items"], f"{path}[]")
        _check_bounds(schema, path, "minItems", "maxItems", integral=True)
    elif kind == "string":
        _check_bounds(schema, path, "minLength", "maxLength", integral=True)
        enum = schema.get("enum")
        if enum is not None and (not isinstance(enum, list) or not enum or not all(isinstance(v, str) for v in enum)):
            raise SchemaError(f"{path}.enum must be a non-empty list of strings")
    elif kind in ("number", "integer"):
        _check_bounds(schema, path, "minimum", "maximum", integral=False)


def _check_bounds(schema: JsonSchema, path: str, low: str, high: str, *, integral: bool) -> None:
    """Check that a pair of bound keywords holds numbers with low <= high."""
    values = {}
    for key in (low, high):
        if key in schema:
            value = schema[key]
            ok = isinstance(value, int) if integral else isinstance(value, (int, float))
            if not ok or isinstance(value, bool) or (integral and value < 0):
                raise SchemaError(f"{path}.{key} must be a {'non-negative integer' if integral else 'number'}")
            values[key] = value
    if len(values) == 2 and values[low] > values[high]:
        raise SchemaError(f"{path}: {low} {values[low]} exceeds {high} {values[high]}")


def _count_errors(path: str, n: int, schema: JsonSchema, key: str, below: str, above: str) -> list[str]:
    """A count (items, characters) against the schema's ``min<key>``/``max<key>``."""
    out = []
    if n < schema.get(f"min{key}", 0):
        out.append(f"{path}: {below.format(n=n)} min{key} {schema[f'min{key}']}")
    if f"max{key}" in schema and n > schema[f"max{key}"]:
        out.append(f"{path}: {above.format(n=n)} max{key} {schema[f'max{key}']}")
    return out


def validate(instance: Any, schema: JsonSchema, path: str = "$") -> list[str]:
    """Return the ways `instance` violates `schema` (empty when it conforms).

    Each message starts with the JSON path of the offending value, e.g.
    ``$.parameter[2]: 7.5 is above the maximum 5``.
    """
    kind = schema["type"]
    errors: list[str] = []
    if kind == "object":
        if not isinstance(instance, dict):
            return [f"{path}: expected an object, got {_json_type(instance)}"]
        properties = schema.get("properties", {})
        for name in schema.get("required", []):
            if name not in instance:
                errors.append(f"{path}: missing required property {name!r}")
        for name, value in instance.items():
            if name in properties:
                errors.extend(validate(value, properties[name], f"{path}.{name}"))
            else:
                errors.append(f"{path}: unexpected property {name!r}")
    elif kind == "array":
        if not isinstance(instance, list):
            return [f"{path}: expected an array, got {_json_type(instance)}"]
        errors.extend(_count_errors(path, len(instance), schema, "Items", "{n} items, fewer than", "{n} items, more than"))
        for index, item in enumerate(instance):
            errors.extend(validate(item, schema["items"], f"{path}[{index}]"))
    elif kind == "string":
        if not isinstance(instance, str):
            return [f"{path}: expected a string, got {_json_type(instance)}"]
        errors.extend(_count_errors(path, len(instance), schema, "Length", "length {n} is below",
                                    "length {n} exceeds"))
        if "enum" in schema and instance not in schema["enum"]:
            errors.append(f"{path}: {instance!r} is not one of {schema['enum']}")
    elif kind in ("number", "integer"):
        if not finite_number(instance) or (kind == "integer" and not float(instance).is_integer()):
            return [f"{path}: expected {'an integer' if kind == 'integer' else 'a number'}, got {_json_type(instance)}"]
        if "minimum" in schema and instance < schema["minimum"]:
            errors.append(f"{path}: {instance} is below the minimum {schema['minimum']}")
        if "maximum" in schema and instance > schema["maximum"]:
            errors.append(f"{path}: {instance} is above the maximum {schema['maximum']}")
    elif kind == "boolean" and not isinstance(instance, bool):
        errors.append(f"{path}: expected a boolean, got {_json_type(instance)}")
    return errors


def parse_answer(text: str) -> tuple[Any, str | None]:
    """Parse the JSON object a model answered with.

    Without grammar-constrained decoding a model may wrap its JSON in prose or a
    Markdown fence, so when the whole text is not JSON we try the span from the first
    ``{`` to the last ``}``.

    Returns
    -------
    tuple
        ``(value, None)`` on success, ``(None, message)`` when no JSON could be read.
    """
    stripped = text.strip()
    if not stripped:
        return None, "empty answer, expected JSON"
    try:
        return json.loads(stripped, parse_constant=_reject_constant), None
    except ValueError as first:
        start, end = stripped.find("{"), stripped.rfind("}")
        if 0 <= start < end:
            try:
                return json.loads(stripped[start : end + 1], parse_constant=_reject_constant), None
            except ValueError:
                pass
        return None, f"invalid JSON: {first}"


def _reject_constant(name: str) -> Any:
    """Refuse NaN and Infinity, which are not JSON."""
    raise ValueError(f"{name} is not valid JSON")


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    return "object" if isinstance(value, dict) else type(value).__name__
