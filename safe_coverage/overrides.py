"""Typed `KEY=VALUE` overrides of the config dataclasses.

One grammar serves every place a user types a setting (`--set` of each subcommand,
YAML presets): the value is read as YAML, then coerced to the type the dataclass
field declares (`typing.get_type_hints`), so that

- `lr_actor=1e-3` is a float (YAML 1.1 reads `1e-3` as a string),
- `exploration_frames=2e6` is the integer 2000000 (integral values only),
- `spawn_center=[5,5]` is the tuple `(5.0, 5.0)`,
- `time_budget_s=none` is `None` where the field allows it,
- `gamma=high` fails with the field's name and the type it expects.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from typing import Any, Literal, Union

import yaml

__all__ = ["OverrideError", "coerce", "coerce_fields", "describe", "field_types", "split_item"]


class OverrideError(ValueError):
    """A `KEY=VALUE` override that does not parse or does not fit its field's type."""


_NONE_WORDS = ("none", "null", "~")


def _args(hint: Any) -> tuple[Any, ...]:
    return typing.get_args(hint)


def _is_union(hint: Any) -> bool:
    return typing.get_origin(hint) in (Union, types.UnionType)


def describe(hint: Any) -> str:
    """A short phrase for the values of a type (used in error messages)."""
    if hint is Any:
        return "any value"
    if hint is type(None):
        return "none"
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a number"
    if hint is str:
        return "a string"
    origin = typing.get_origin(hint)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in _args(hint))
    if _is_union(hint):
        return " or ".join(describe(a) for a in _args(hint))
    if origin is tuple:
        args = _args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of ({describe(args[0])})"
        return f"a list of {len(args)} values ({', '.join(describe(a) for a in args)})"
    if origin is dict or hint is dict:
        return "a mapping {key: value}"
    return getattr(hint, "__name__", str(hint))


class _Mismatch(Exception):
    pass


def _coerce(hint: Any, value: Any) -> Any:
    if hint is Any:
        return value
    if hint is type(None):
        if value is None or (isinstance(value, str) and value.strip().lower() in _NONE_WORDS):
            return None
        raise _Mismatch
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in ("true", "false"):
            return value.strip().lower() == "true"
        raise _Mismatch
    if hint is int:
        if isinstance(value, bool):
            raise _Mismatch
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise _Mismatch from None
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            return int(value)
        raise _Mismatch
    if hint is float:
        if isinstance(value, bool):
            raise _Mismatch
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                raise _Mismatch from None
        raise _Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)  # "--set logdir=2024": the text the user typed
        raise _Mismatch
    origin = typing.get_origin(hint)
    if origin is Literal:
        for option in _args(hint):
            if value == option and type(value) is type(option):
                return option
        raise _Mismatch
    if _is_union(hint):
        options = _args(hint)
        # None first (so "none" is None, not the string), then the other members in order
        for option in sorted(options, key=lambda a: a is not type(None)):
            try:
                return _coerce(option, value)
            except _Mismatch:
                continue
        raise _Mismatch
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        args = _args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v) for v in value)
        if len(args) != len(value):
            raise _Mismatch
        return tuple(_coerce(a, v) for a, v in zip(args, value))
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise _Mismatch
        return dict(value)
    if isinstance(hint, type) and isinstance(value, hint):
        return value
    raise _Mismatch


def coerce(hint: Any, value: Any, where: str = "value") -> Any:
    """`value` converted to the type `hint` (see the module docstring).

    Raises:
        OverrideError: naming `where`, the value and the expected type.
    """
    try:
        return _coerce(hint, value)
    except _Mismatch:
        raise OverrideError(f"{where}={value!r}: expected {describe(hint)}") from None


@functools.cache
def field_types(cls: type) -> dict[str, Any]:
    """`{field: type}` of a dataclass, with its string annotations resolved."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls)}


def coerce_fields(cls: type, data: dict[str, Any], where: str | None = None) -> dict[str, Any]:
    """Every `data` entry coerced to the type of the field of `cls` it names.

    Raises:
        OverrideError: an unknown field (the message lists the valid ones), or a value
            that does not fit its field.
    """
    hints = field_types(cls)
    where = where or cls.__name__
    unknown = sorted(set(data) - set(hints))
    if unknown:
        raise OverrideError(f"unknown {cls.__name__} field(s) {unknown} in {where}; "
                            f"valid fields: {sorted(hints)}")
    return {k: coerce(hints[k], v, f"{cls.__name__}.{k}") for k, v in data.items()}


def split_item(item: str) -> tuple[str, Any]:
    """`"KEY=VALUE"` -> `(KEY, VALUE read as YAML)`.

    Raises:
        OverrideError: no `=`, an empty key, or a value that is not valid YAML.
    """
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise OverrideError(f"override {item!r} must look like KEY=VALUE (e.g. gamma=0.97)")
    try:
        value = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0]
        raise OverrideError(f"override {item!r}: the value is not valid YAML ({first})") from None
    return key, value
