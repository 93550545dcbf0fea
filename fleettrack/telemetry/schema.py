"""The telemetry payloads' JSON Schema and the check of an object against it (pure,
stdlib only).

The schema is package data, ``fleettrack/schemas/telemetry-v1.json``, one ``$defs``
entry per message of `fleettrack.telemetry.topics`. `validate(name, obj)` checks an
object against it with a small subset of JSON Schema: type, required, properties,
additionalProperties, propertyNames, enum, const, minimum/maximum, maxLength, items,
minItems/maxItems, pattern, $ref.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Mapping
from importlib import resources
from typing import Any


class PayloadError(ValueError):
    """A payload (ours to send, or one received from the network) does not fit the schema."""


@functools.cache
def load_schema() -> dict[str, Any]:
    """The JSON Schema of the v1 payloads (package data)."""
    text = resources.files("fleettrack").joinpath("schemas/telemetry-v1.json").read_text("utf-8")
    schema: dict[str, Any] = json.loads(text)
    return schema


def validate(name: str, obj: Any) -> None:
    """Check `obj` against ``$defs/<name>`` of the schema; raise `PayloadError` with the path."""
    schema = load_schema()
    defs = schema["$defs"]
    if name not in defs:
        raise KeyError(f"no message {name!r} in the schema; have {sorted(defs)}")
    errors: list[str] = []
    _check(defs[name], obj, name, defs, errors)
    if errors:
        raise PayloadError("; ".join(errors[:5]))


_TYPES: dict[str, Any] = {
    "object": dict,
    "array": list,
    "string": str,
    "boolean": bool,
    "null": type(None),
}


def _is_type(value: Any, t: str) -> bool:
    if t == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if t == "number":
        return (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and math.isfinite(value)
        )
    return isinstance(value, _TYPES[t])


def _check(schema: Mapping[str, Any], value: Any, path: str, defs: Mapping[str, Any],
           errors: list[str]) -> None:
    if "$ref" in schema:
        ref = schema["$ref"]
        schema = defs[ref.rsplit("/", 1)[-1]]
    t = schema.get("type")
    if t is not None:
        types = [t] if isinstance(t, str) else list(t)
        if not any(_is_type(value, x) for x in types):
            errors.append(f"{path}: expected {'|'.join(types)}, got {value!r:.40}")
            return
    if "const" in schema and value != schema["const"]:
        errors.append(f"{path}: must be {schema['const']!r}, got {value!r:.40}")
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{path}: must be one of {schema['enum']}, got {value!r:.40}")
    if isinstance(value, int | float) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            errors.append(f"{path}: must be >= {schema['minimum']}, got {value}")
        if "maximum" in schema and value > schema["maximum"]:
            errors.append(f"{path}: must be <= {schema['maximum']}, got {value}")
    if isinstance(value, str):
        if "maxLength" in schema and len(value) > schema["maxLength"]:
            errors.append(f"{path}: longer than {schema['maxLength']} characters")
        if "pattern" in schema and not re.search(schema["pattern"], value):
            errors.append(f"{path}: {value!r:.40} does not match {schema['pattern']}")
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            errors.append(f"{path}: needs at least {schema['minItems']} items")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            errors.append(f"{path}: at most {schema['maxItems']} items")
        if "items" in schema:
            for i, item in enumerate(value):
                _check(schema["items"], item, f"{path}[{i}]", defs, errors)
    if isinstance(value, dict):
        for key in schema.get("required", ()):
            if key not in value:
                errors.append(f"{path}: missing required field {key!r}")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        pattern_props = schema.get("propertyNames", {}).get("pattern")
        for key, item in value.items():
            if pattern_props and not re.search(pattern_props, key):
                errors.append(f"{path}: key {key!r} does not match {pattern_props}")
            if key in props:
                _check(props[key], item, f"{path}.{key}", defs, errors)
            elif extra is False:
                errors.append(f"{path}: unknown field {key!r}")
            elif isinstance(extra, dict):
                _check(extra, item, f"{path}.{key}", defs, errors)
