"""A small interpreter of the JSON Schema subset the project's file formats use.

Blender's Python has no ``jsonschema``; the add-on ships this module with the formats, so
poses.jsonl and world.json are checked against their schema files inside Blender too (tests
also run the full ``jsonschema`` validator against the same files).  Supported: ``type``,
``enum``, ``oneOf``, ``$ref`` (local), ``required``, ``properties``, ``additionalProperties``,
``items``, ``minItems``/``maxItems``, ``minimum``/``maximum``/``exclusiveMinimum``,
``minLength``, ``pattern``, ``minProperties``.
"""
from __future__ import annotations

import math
import re
from typing import Any


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


_TYPE_CHECKS = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": is_number,
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


def _resolve(schema: dict, root: dict) -> dict:
    while "$ref" in schema:
        ref = schema["$ref"]
        if not ref.startswith("#/"):
            raise ValueError(f"unsupported $ref {ref!r} in schema")
        node: Any = root
        for part in ref[2:].split("/"):
            node = node[part]
        schema = node
    return schema


def schema_errors(value: Any, schema: dict, root: dict, where: str) -> list[str]:
    """Errors of ``value`` against ``schema`` (``root``: the whole schema, for ``$ref``); each names ``where``."""
    schema = _resolve(schema, root)
    if "oneOf" in schema:
        branches = [schema_errors(value, sub, root, where) for sub in schema["oneOf"]]
        passing = sum(1 for errs in branches if not errs)
        if passing == 1:
            return []
        if passing == 0:
            return min(branches, key=len)
        return [f"{where}: matches more than one alternative"]
    errors: list[str] = []
    if "type" in schema and not _TYPE_CHECKS[schema["type"]](value):
        return [f"{where}: expected {schema['type']}, got {type(value).__name__} {value!r:.60}"]
    if "enum" in schema and value not in schema["enum"]:
        return [f"{where}: {value!r} is not one of {schema['enum']}"]
    if is_number(value):
        if "minimum" in schema and value < schema["minimum"]:
            errors.append(f"{where}: {value} is below the minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            errors.append(f"{where}: {value} is above the maximum {schema['maximum']}")
        if "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]:
            errors.append(f"{where}: {value} must be greater than {schema['exclusiveMinimum']}")
    if isinstance(value, str):
        if len(value) < schema.get("minLength", 0):
            errors.append(f"{where}: string is empty")
        if "pattern" in schema and not re.search(schema["pattern"], value):
            errors.append(f"{where}: {value!r} does not match {schema['pattern']}")
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", len(value)):
            errors.append(f"{where}: expected {schema.get('minItems')}..{schema.get('maxItems')} items, got {len(value)}")
        if "items" in schema:
            for i, item in enumerate(value):
                errors += schema_errors(item, schema["items"], root, f"{where}[{i}]")
    if isinstance(value, dict):
        for key in schema.get("required", ()):
            if key not in value:
                errors.append(f"{where}: missing required field {key!r}")
        if len(value) < schema.get("minProperties", 0):
            errors.append(f"{where}: needs at least {schema['minProperties']} entries")
        props = schema.get("properties", {})
        extra_rule = schema.get("additionalProperties", True)
        for key, item in value.items():
            if key in props:
                errors += schema_errors(item, props[key], root, f"{where}.{key}")
            elif extra_rule is False:
                errors.append(f"{where}: unknown field {key!r}")
            elif isinstance(extra_rule, dict):
                errors += schema_errors(item, extra_rule, root, f"{where}.{key}")
    return errors
