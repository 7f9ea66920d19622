"""Conversion between the wire's JSON and the client's dataclasses, driven by type hints.

One generic codec instead of a hand-written ``from_json`` per class, so a field added to a
dataclass is parsed and sent without further code, and the drift test can read the same type
hints to compare every class with the coordinator's schema.

Conventions (those of the ``opesel-protocol`` crate):
- enums are strings, typed as ``Literal[...]`` so the allowed values are part of the hint;
- internally tagged unions (``{"type": "uniform", ...}``) are ``Union`` of dataclasses that
  each carry their tag in a ``TYPE`` class variable;
- ``Optional`` fields left at ``None`` are omitted from requests (the coordinator fills in its
  defaults).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import typing
from typing import Any, Dict, List, Literal, Optional, Union, get_args, get_origin

from .errors import DecodeError

_NONE = type(None)


@functools.lru_cache(maxsize=None)
def hints(cls: type) -> Dict[str, Any]:
    """The resolved type hints of a dataclass's fields."""
    module = sys.modules[cls.__module__]
    return typing.get_type_hints(cls, vars(module))


def is_optional(tp: Any) -> bool:
    return get_origin(tp) is Union and _NONE in get_args(tp)


def strip_optional(tp: Any) -> Any:
    if is_optional(tp):
        rest = [a for a in get_args(tp) if a is not _NONE]
        return rest[0] if len(rest) == 1 else Union[tuple(rest)]
    return tp


def tagged_variants(tp: Any) -> Optional[List[type]]:
    """The variants of an internally tagged union, or None when ``tp`` is not one."""
    if get_origin(tp) is Union:
        args = [a for a in get_args(tp) if a is not _NONE]
        if args and all(dataclasses.is_dataclass(a) and hasattr(a, "TYPE") for a in args):
            return args
    return None


def decode(tp: Any, value: Any, path: str = "$") -> Any:
    """Parses ``value`` (decoded JSON) as ``tp``; raises DecodeError naming the path."""
    if tp is Any:
        return value
    if is_optional(tp):
        if value is None:
            return None
        return decode(strip_optional(tp), value, path)
    variants = tagged_variants(tp)
    if variants is not None:
        if not isinstance(value, dict) or "type" not in value:
            raise DecodeError(f"{path}: expected an object with a 'type' tag, got {value!r:.80}")
        for v in variants:
            if v.TYPE == value["type"]:
                return decode(v, value, path)
        raise DecodeError(f"{path}.type: unknown variant {value['type']!r}")
    origin = get_origin(tp)
    if origin is Literal:
        if value not in get_args(tp):
            raise DecodeError(f"{path}: {value!r} is not one of {list(get_args(tp))}")
        return value
    if origin in (list, List):
        if not isinstance(value, list):
            raise DecodeError(f"{path}: expected a list, got {type(value).__name__}")
        (item,) = get_args(tp)
        return [decode(item, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if origin in (dict, Dict):
        if not isinstance(value, dict):
            raise DecodeError(f"{path}: expected an object, got {type(value).__name__}")
        key_tp, val_tp = get_args(tp)
        return {
            decode(key_tp, k, f"{path}.{k}"): decode(val_tp, v, f"{path}.{k}")
            for k, v in value.items()
        }
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise DecodeError(f"{path}: expected an object, got {type(value).__name__}")
        kwargs = {}
        for f in dataclasses.fields(tp):
            if f.name == "type" or not f.init:
                continue
            if f.name in value:
                kwargs[f.name] = decode(hints(tp)[f.name], value[f.name], f"{path}.{f.name}")
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                if is_optional(hints(tp)[f.name]):
                    kwargs[f.name] = None
                else:
                    raise DecodeError(f"{path}.{f.name}: missing")
        return tp(**kwargs)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DecodeError(f"{path}: expected a number, got {value!r:.80}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DecodeError(f"{path}: expected an integer, got {value!r:.80}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise DecodeError(f"{path}: expected true or false, got {value!r:.80}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise DecodeError(f"{path}: expected a string, got {value!r:.80}")
        return value
    raise TypeError(f"no wire decoding for {tp!r}")


def encode(value: Any) -> Any:
    """The JSON form of a dataclass (recursively), omitting fields left at ``None``."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: Dict[str, Any] = {}
        tag = getattr(type(value), "TYPE", None)
        if tag is not None:
            out["type"] = tag
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if v is None:
                continue
            out[f.name] = encode(v)
        return out
    if isinstance(value, dict):
        return {str(k): encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [encode(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    return value
