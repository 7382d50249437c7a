"""Typed, validated stage parameters.

A stage's parameters are a dataclass whose fields are declared with :func:`param`, which records
units, range and documentation. :func:`build_params` turns the raw TOML table of a manifest into an
instance, raising :class:`~aosim.errors.ParamError` with the dotted key and what was expected.
The runtime knows no physics: ranges are declared by each stage, not here.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any

from aosim.errors import ParamError

_MISSING = dataclasses.MISSING


def param(default: Any = _MISSING, *, units: str = "", doc: str = "", gt=None, ge=None, lt=None,
          le=None, choices=None, min_len: int | None = None, max_len: int | None = None,
          default_factory: Any = _MISSING) -> Any:
    """Declare a parameter field with its units ("m", "rad", "arcsec", "s", "" ...) and range."""
    meta = {"units": units, "doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices,
            "min_len": min_len, "max_len": max_len}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    if isinstance(default, (list, dict)):
        value = default
        return dataclasses.field(default_factory=lambda: typing.cast(Any, type(value))(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass
class NoParams:
    """Parameters of a stage that takes none."""


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _check_range(value, meta, key):
    for bound, op, word in (("gt", lambda a, b: a > b, ">"), ("ge", lambda a, b: a >= b, ">="),
                            ("lt", lambda a, b: a < b, "<"), ("le", lambda a, b: a <= b, "<=")):
        limit = meta.get(bound)
        if limit is not None and not op(value, limit):
            raise ParamError(key, f"expected a value {word} {limit}{_units(meta)}, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ParamError(key, f"expected one of {sorted(choices)}, got {value!r}")


def _units(meta) -> str:
    return f" {meta['units']}" if meta.get("units") else ""


def coerce(tp, value, key: str, meta: dict | None = None):  # noqa: C901 (known: issue #18 item 5 breaks it up)
    """Convert a TOML value to the annotated type ``tp``; raise ParamError naming ``key``."""
    meta = meta or {}
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(arg, value, key, meta)
            except ParamError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise ParamError(errors[0].key, errors[0].expected)
        raise ParamError(key, f"expected {_type_name(tp)}, got {value!r}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ParamError(key, f"expected a table ({tp.__name__}), got {value!r}")
        return build_params(tp, value, key)
    if origin in (list, tuple):
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ParamError(key, f"expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ParamError(key, f"expected a list of {len(args)} values, got {len(value)}")
            items = [coerce(a, v, f"{key}[{i}]", {}) for i, (a, v) in enumerate(zip(args, value))]
        else:
            item_tp = args[0] if args else Any
            items = [coerce(item_tp, v, f"{key}[{i}]", _item_meta(meta)) for i, v in enumerate(value)]
        if meta.get("min_len") is not None and len(items) < meta["min_len"]:
            raise ParamError(key, f"expected at least {meta['min_len']} entries, got {len(items)}")
        if meta.get("max_len") is not None and len(items) > meta["max_len"]:
            raise ParamError(key, f"expected at most {meta['max_len']} entries, got {len(items)}")
        return tuple(items) if origin is tuple else items
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ParamError(key, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(key, f"expected an integer{_units(meta)}, got {value!r}")
        _check_range(value, meta, key)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(key, f"expected a number{_units(meta)}, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise ParamError(key, f"expected a number{_units(meta)}, got NaN")
        _check_range(value, meta, key)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ParamError(key, f"expected a string, got {value!r}")
        _check_range(value, {"choices": meta.get("choices")}, key)
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ParamError(key, f"expected a table, got {value!r}")
        return dict(value)
    raise ParamError(key, f"unsupported parameter type {_type_name(tp)}")


def _item_meta(meta: dict) -> dict:
    """Range bounds of a list parameter apply to each item."""
    return {k: v for k, v in meta.items() if k not in ("min_len", "max_len")}


def build_params(cls, raw: dict | None, prefix: str = "params"):
    """Build a ``cls`` dataclass instance from a raw mapping, validating every field.

    Unknown keys and missing required keys raise ParamError naming ``prefix.key``.
    """
    raw = dict(raw or {})
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ParamError(f"{prefix}.{unknown[0]}", f"unknown parameter; expected one of {sorted(fields)}")
    kwargs = {}
    for name, field in fields.items():
        key = f"{prefix}.{name}"
        if name in raw:
            kwargs[name] = coerce(hints[name], raw[name], key, dict(field.metadata))
        elif field.default is _MISSING and field.default_factory is _MISSING:
            raise ParamError(key, "required parameter is missing")
    instance = cls(**kwargs)
    check = getattr(instance, "validate", None)
    if callable(check):
        try:
            check()
        except ParamError as exc:
            raise ParamError(prefix, str(exc)) from None
    return instance


def describe_params(instance) -> list[dict]:
    """List of {name, type, units, doc, value} for every field (for `params` listings)."""
    hints = typing.get_type_hints(type(instance))
    out = []
    for f in dataclasses.fields(instance):
        out.append({"name": f.name, "type": _type_name(hints[f.name]), "units": f.metadata.get("units", ""),
                    "doc": f.metadata.get("doc", ""), "value": to_plain(getattr(instance, f.name))})
    return out


def to_plain(value):
    """Parameters as plain JSON/msgpack-able values (dataclasses become dicts)."""
    if dataclasses.is_dataclass(value):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    return value
