"""The JSON-schema subset: schema checks, validation, answer parsing, bounded grammar."""

from __future__ import annotations

import re

import pytest
from hypothesis import given
from hypothesis import strategies as st
from llm_fixtures import DESIGN_SCHEMA

from controlagent.llm.errors import SchemaError
from controlagent.llm.grammar import FRACTION_DIGITS, INTEGRAL_DIGITS, STRING_CAP, schema_to_gbnf
from controlagent.llm.schema import check_schema, parse_answer, validate


def test_design_schema_is_supported() -> None:
    check_schema(DESIGN_SCHEMA)


@pytest.mark.parametrize(
    "schema, message",
    [
        ({"type": "string", "pattern": "a+"}, "pattern"),
        ({"type": "object", "properties": {"a": {"type": "number"}}, "required": ["b"]}, "required"),
        ({"type": "object", "properties": {}, "additionalProperties": True}, "additionalProperties"),
        ({"type": "array"}, "items"),
        ({"type": "tuple"}, "unsupported"),
        ({"type": "number", "minimum": 3, "maximum": 1}, "exceeds"),
        ({"type": "string", "maxLength": -1}, "non-negative"),
        ({"type": "string", "enum": []}, "enum"),
        ([], "JSON object"),
    ],
)
def test_unsupported_schemas_are_refused(schema: object, message: str) -> None:
    with pytest.raises(SchemaError, match=message):
        check_schema(schema)  # type: ignore[arg-type]


def test_valid_design_answer_passes() -> None:
    assert validate({"design": "PI with crossover at 1 rad/s", "parameter": [1.5, 0.2]}, DESIGN_SCHEMA) == []


@pytest.mark.parametrize(
    "answer, fragment",
    [
        ({"design": "x"}, "missing required property 'parameter'"),
        ({"design": "x", "parameter": [1.0]}, "fewer than minItems 2"),
        ({"design": "x", "parameter": [1, 2, 3, 4]}, "more than maxItems 3"),
        ({"design": "x", "parameter": [1, "2"]}, "$.parameter[1]: expected a number"),
        ({"design": "x", "parameter": [1, True]}, "$.parameter[1]: expected a number, got boolean"),
        ({"design": "x" * 401, "parameter": [1, 2]}, "exceeds maxLength 400"),
        ({"design": "x", "parameter": [1, 2], "extra": 1}, "unexpected property 'extra'"),
        ([1, 2], "expected an object, got array"),
    ],
)
def test_violations_name_the_path(answer: object, fragment: str) -> None:
    errors = validate(answer, DESIGN_SCHEMA)
    assert any(fragment in error for error in errors), errors


def test_number_bounds_and_integers() -> None:
    schema = {"type": "integer", "minimum": 0, "maximum": 10}
    assert validate(3, schema) == []
    assert validate(3.0, schema) == []
    assert "below the minimum" in validate(-1, schema)[0]
    assert "above the maximum" in validate(11, schema)[0]
    assert "expected an integer" in validate(2.5, schema)[0]


def test_parse_answer_reads_json_in_a_fence() -> None:
    value, error = parse_answer('Sure!\n```json\n{"design": "d", "parameter": [1, 2]}\n```')
    assert error is None and value == {"design": "d", "parameter": [1, 2]}


@pytest.mark.parametrize("text", ["", "   ", '{"design": ', "NaN", '{"a": NaN}', "no json here"])
def test_parse_answer_reports_garbage(text: str) -> None:
    value, error = parse_answer(text)
    assert value is None and error


@given(
    design=st.text(max_size=400),
    parameter=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=2, max_size=3),
)
def test_every_conforming_answer_validates(design: str, parameter: list[float]) -> None:
    assert validate({"design": design, "parameter": parameter}, DESIGN_SCHEMA) == []


@given(parameter=st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=8))
def test_item_count_outside_bounds_is_reported(parameter: list[float]) -> None:
    errors = validate({"design": "d", "parameter": parameter}, DESIGN_SCHEMA)
    assert (errors == []) == (2 <= len(parameter) <= 3)


def test_grammar_bounds_every_value() -> None:
    grammar = schema_to_gbnf(DESIGN_SCHEMA)
    rules = dict(line.split(" ::= ", 1) for line in grammar.strip().splitlines())
    assert "char{0,400}" in rules["root-design"]
    assert '("," ws root-parameter-item){1,2}' in rules["root-parameter"]
    number = rules["root-parameter-item"]
    assert f"[0-9]{{0,{INTEGRAL_DIGITS - 1}}}" in number and f"[0-9]{{1,{FRACTION_DIGITS}}}" in number
    assert "[eE]" not in number
    assert rules["root"].startswith('"{" ws root-design "," ws root-parameter')


def test_grammar_uses_number_bounds() -> None:
    grammar = schema_to_gbnf({"type": "object", "properties": {"k": {"type": "number", "minimum": 0, "maximum": 250}}})
    rule = next(line for line in grammar.splitlines() if line.startswith("root-k ::="))
    assert '"-"' not in rule
    assert "[0-9]{0,2}" in rule


def test_grammar_keeps_the_property_order() -> None:
    schema = {
        "type": "object",
        "properties": {"summary": {"type": "string"}, "agent": {"type": "integer"}, "note": {"type": "string"}},
        "required": ["summary", "agent"],
    }
    root = next(line for line in schema_to_gbnf(schema).splitlines() if line.startswith("root ::="))
    assert root.index("root-summary") < root.index("root-agent") < root.index("root-note")


def test_grammar_enumerates_small_integer_ranges() -> None:
    grammar = schema_to_gbnf(
        {"type": "object", "properties": {"agent": {"type": "integer", "minimum": 1, "maximum": 6}}}
    )
    rule = next(line for line in grammar.splitlines() if line.startswith("root-agent ::="))
    assert rule.endswith('("1" | "2" | "3" | "4" | "5" | "6") ws')


def test_grammar_caps_unbounded_strings_and_arrays() -> None:
    grammar = schema_to_gbnf(
        {
            "type": "object",
            "properties": {"s": {"type": "string"}, "a": {"type": "array", "items": {"type": "boolean"}}},
        }
    )
    assert f"char{{0,{STRING_CAP}}}" in grammar
    assert re.search(r"\{0,\d+\}", grammar.split("root-a ::=")[1])


def test_grammar_for_enum_and_optional_properties() -> None:
    grammar = schema_to_gbnf(
        {
            "type": "object",
            "properties": {"kind": {"type": "string", "enum": ["pi", 'p"d']}, "n": {"type": "integer"}},
        }
    )
    assert '"\\"pi\\""' in grammar and '"\\"p\\\\\\"d\\""' in grammar
    root = next(line for line in grammar.splitlines() if line.startswith("root ::="))
    assert "| root-n" in root and root.rstrip().endswith(')? "}" ws')


def test_grammar_rejects_unsupported_schema() -> None:
    with pytest.raises(SchemaError):
        schema_to_gbnf({"type": "object", "properties": {"a": {"type": "string", "format": "date"}}})
