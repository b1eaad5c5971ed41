"""Frozen dataclasses <-> plain JSON values, checked against the dataclasses' type hints: how
checkpoint sidecars and sample-cache manifests are written and read back."""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from pathlib import Path

# dataclass field metadata: the value a field takes when a sidecar leaves it out, where that is not
# its default (e.g. SamplingConfig.red_light_weight: 3.0 for new runs, 1.0 for the checkpoints
# trained before the red-light flag, which did not up-weight those frames)
JSON_ABSENT = "json_absent"


def to_json_value(value):
    """Frozen dataclasses, enums, tuples and scalars -> plain JSON values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_json_value(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (tuple, list)):
        return [to_json_value(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


class SchemaError(Exception):
    """A JSON value that does not fit its type; the message names where."""


def from_json_value(hint, value, where: str):
    """A JSON value checked against the type `hint` and converted (dataclasses, enums, tuples,
    unions); raises SchemaError naming the place `where` on any mismatch."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        errors = []
        options = [o for o in typing.get_args(hint) if value is None or o is not type(None)]
        for option in options:
            try:
                return from_json_value(option, value, where)
            except SchemaError as e:
                errors.append(str(e))
        raise SchemaError(errors[0] if len(errors) == 1 else f"{where}: {str(value)[:80]} fits none of {hint}")
    if hint is type(None):
        if value is not None:
            raise SchemaError(f"{where}: expected null")
        return None
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise SchemaError(f"{where}: expected an object for {hint.__name__}")
        fields = {f.name: f for f in dataclasses.fields(hint)}
        hints = typing.get_type_hints(hint)
        unknown = sorted(set(value) - set(fields))
        missing = sorted(set(fields) - set(value) - {name for name, f in fields.items() if _has_default(f)})
        if unknown:
            raise SchemaError(f"{where}: unknown key {unknown[0]!r}")
        if missing:
            raise SchemaError(f"{where}: missing key {missing[0]!r}")
        kwargs = {name: from_json_value(hints[name], value[name], f"{where}.{name}") for name in fields
                  if name in value}
        # a field whose default is for new runs can say what its absence in an older sidecar means
        kwargs.update({name: f.metadata[JSON_ABSENT] for name, f in fields.items()
                       if name not in value and JSON_ABSENT in f.metadata})
        try:
            return hint(**kwargs)
        except (ValueError, TypeError) as e:
            raise SchemaError(f"{where}: {e}") from None
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            raise SchemaError(f"{where}: {value!r} is not one of {[m.value for m in hint]}") from None
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list):
            raise SchemaError(f"{where}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(from_json_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise SchemaError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(from_json_value(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is bool:
        if not isinstance(value, bool):
            raise SchemaError(f"{where}: expected true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SchemaError(f"{where}: expected an integer")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SchemaError(f"{where}: expected a number")
        if not math.isfinite(value):  # Python's json reads NaN and Infinity; no field may hold them
            raise SchemaError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise SchemaError(f"{where}: expected a string")
        return value
    raise SchemaError(f"{where}: unsupported type {hint}")


def _has_default(f: dataclasses.Field) -> bool:
    """A field added after the format's first checkpoints: older sidecars may leave it out."""
    return f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
