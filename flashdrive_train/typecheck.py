"""One reading of a dataclass's annotations, used wherever a config value is checked against them.

``schema`` (the composed Hydra config) and ``model.config`` (a checkpoint's ``config.json``) both take
a field's type from ``field_types`` and name it with ``type_name``; ``fits`` says whether a plain
(JSON or YAML) value fits an annotation. Nothing here imports torch.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
import types
import typing
from collections.abc import Mapping
from typing import Any

UNIONS = (typing.Union, types.UnionType)


class ConfigFieldError(ValueError):
    """A field of a checkpoint's config.json of the wrong type, or a required one absent."""


@functools.cache
def field_types(cls: type) -> dict[str, Any]:
    """A dataclass's fields and their resolved types (ClassVars left out)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in typing.get_type_hints(cls).items() if k in names}


def fits(value: Any, tp: Any) -> bool:
    """Whether a JSON value fits a field annotation (an int fits a float; a list fits a tuple)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return True
    if origin in UNIONS:
        return any(fits(value, a) for a in args)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp in (int, float):
        kind = numbers.Integral if tp is int else numbers.Real
        return isinstance(value, kind) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(fits(v, args[0]) for v in value)
        return len(value) == len(args) and all(fits(v, a) for v, a in zip(value, args, strict=True))
    if origin is dict or tp is dict:
        return isinstance(value, Mapping)
    if dataclasses.is_dataclass(tp):
        return isinstance(value, tp | Mapping)
    return True


def type_name(tp: Any, mapping: str = "a mapping") -> str:
    """``tp`` as a config's reader says it: ``int | null``, ``a list of float``, ``a mapping`` (JSON's
    readers call it ``an object``: ``mapping`` names it)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in UNIONS:
        return " | ".join(type_name(a, mapping) for a in args)
    if tp is type(None):
        return "null"
    if origin is list:
        return f"a list of {type_name(args[0], mapping)}" if args else "a list"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {type_name(args[0], mapping)}"
        return f"a list of {len(args)} ({', '.join(type_name(a, mapping) for a in args)})"
    if origin is dict or tp is dict or dataclasses.is_dataclass(tp):
        return mapping
    return getattr(tp, "__name__", str(tp))
