"""Strict JSON round trips for the config dataclasses: `JsonConfig.to_dict()` / `Cls.from_dict(d)`.

A config comes from files people edit and from environment variables (IMITATOR_ADAPT_CONFIG), so a
typo or a quoted number must be an error that names the key, never a silently kept default.
Rules, by the field's annotation: int (not bool), float (int accepted), str, bool, dict, tuples
(from JSON lists, with their length), and `X | None`. Numpy-free and torch-free.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any, Union


class ConfigError(ValueError):
    """A config dict that does not fit its dataclass; the message names the key and what was expected."""


def _check(cls_name: str, key: str, tp, value):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in (a for a in args if a is not type(None)):
            try:
                return _check(cls_name, key, a, value)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{cls_name}.{key}: {value!r} fits none of {tp}")
    bad = ConfigError(f"{cls_name}.{key}: expected {getattr(tp, '__name__', tp)}, got {type(value).__name__} {value!r}")
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    if origin is tuple or tp is tuple:
        if not isinstance(value, (list, tuple)):
            raise bad
        if args and args[-1] is Ellipsis:
            return tuple(_check(cls_name, key, args[0], v) for v in value)
        if args and len(args) != len(value):
            raise ConfigError(f"{cls_name}.{key}: expected {len(args)} values, got {len(value)}")
        return tuple(_check(cls_name, key, a, v) for a, v in zip(args, value, strict=True)) if args else tuple(value)
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise bad
        return value
    if origin is list or tp is list:
        if not isinstance(value, (list, tuple)):
            raise bad
        return list(value)
    raise ConfigError(f"{cls_name}.{key}: unsupported field type {tp}")


class JsonConfig:
    """Mixin for config dataclasses."""

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict | None):
        if d is not None and not isinstance(d, dict):
            raise ConfigError(f"{cls.__name__}: expected a JSON object, got {type(d).__name__}")
        d = dict(d or {})
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls) if f.init]
        unknown = [k for k in d if k not in names]
        if unknown:
            k = unknown[0]
            close = difflib.get_close_matches(str(k), names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f"; known keys: {', '.join(names)}"
            raise ConfigError(f"{cls.__name__}: unknown key {k!r}{hint}")
        return cls(**{k: _check(cls.__name__, k, hints[k], v) for k, v in d.items()})
