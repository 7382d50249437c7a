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


def param(
    default: Any = _MISSING,
    *,
    units: str = "",
    doc: str = "",
    gt=None,
    ge=None,
    lt=None,
    le=None,
    choices=None,
    min_len: int | None = None,
    max_len: int | None = None,
    default_factory: Any = _MISSING,
) -> Any:
    """Declare a parameter field with its units ("m", "rad", "arcsec", "s", "" ...) and range.

    Parameters
    ----------
    default : Any, optional
        The default value (a list or dict default is copied for each instance); none: required.
    units : str, optional
        The units of the value ("m", "rad", "arcsec", "s", "" ...); default "".
    doc : str, optional
        One line of documentation; default "".
    gt, ge, lt, le : float, optional
        Bounds: the value (each item, for a list) must be >, >=, <, <= the bound, in ``units``.
    choices : collection, optional
        The allowed values.
    min_len, max_len : int, optional
        Bounds on the number of entries of a list parameter.
    default_factory : callable, optional
        Makes the default (instead of ``default``).

    Returns
    -------
    dataclasses.Field
        The field, its metadata holding units, doc and range.
    """
    meta = {
        "units": units,
        "doc": doc,
        "gt": gt,
        "ge": ge,
        "lt": lt,
        "le": le,
        "choices": choices,
        "min_len": min_len,
        "max_len": max_len,
    }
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
    for bound, op, word in (
        ("gt", lambda a, b: a > b, ">"),
        ("ge", lambda a, b: a >= b, ">="),
        ("lt", lambda a, b: a < b, "<"),
        ("le", lambda a, b: a <= b, "<="),
    ):
        limit = meta.get(bound)
        if limit is not None and not op(value, limit):
            raise ParamError(key, f"expected a value {word} {limit}{_units(meta)}, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ParamError(key, f"expected one of {sorted(choices)}, got {value!r}")


def _units(meta) -> str:
    return f" {meta['units']}" if meta.get("units") else ""


def coerce(tp, value, key: str, meta: dict | None = None):
    """Convert a TOML value to the annotated type ``tp``.

    One branch per kind of annotation (union, dataclass, list/tuple, Any, scalar, table), in this order.

    Parameters
    ----------
    tp : type
        The field's annotation.
    value : Any
        The TOML value.
    key : str
        Dotted key of the value, for errors.
    meta : dict, optional
        The field's metadata (units and range, :func:`param`); default none.

    Returns
    -------
    Any
        The value as ``tp`` (a dataclass built, a tuple for a tuple annotation, an int as float).

    Raises
    ------
    ParamError
        Naming ``key``, when the value has the wrong type, is out of range or NaN, or ``tp`` is not
        supported.
    """
    meta = meta or {}
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return _coerce_union(tp, value, key, meta)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _coerce_dataclass(tp, value, key)
    if origin in (list, tuple):
        return _coerce_sequence(tp, value, key, meta)
    if tp is Any:
        return value
    for scalar_tp, coerce_scalar in _SCALARS:
        if tp is scalar_tp:
            return coerce_scalar(value, key, meta)
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ParamError(key, f"expected a table, got {value!r}")
        return dict(value)
    raise ParamError(key, f"unsupported parameter type {_type_name(tp)}")


def _coerce_union(tp, value, key: str, meta: dict):
    """Return ``value`` as the first member of the union ``tp`` that accepts it (None if optional)."""
    args = typing.get_args(tp)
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
    if len(errors) == 1:  # an optional X: X's own error says more than "expected X | None"
        raise ParamError(errors[0].key, errors[0].expected)
    raise ParamError(key, f"expected {_type_name(tp)}, got {value!r}")


def _coerce_dataclass(tp: type, value, key: str):
    """Return a nested parameter table: an instance of ``tp`` as it is, a dict built into one."""
    if isinstance(value, tp):
        return value
    if not isinstance(value, dict):
        raise ParamError(key, f"expected a table ({tp.__name__}), got {value!r}")
    return build_params(tp, value, key)


def _coerce_sequence(tp, value, key: str, meta: dict):
    """Return a list (or tuple) parameter, each item coerced, its length checked.

    Fixed-length tuples are coerced item by item; the length is checked against ``min_len`` /
    ``max_len``.
    """
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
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


def _coerce_bool(value, key: str, meta: dict) -> bool:
    if not isinstance(value, bool):
        raise ParamError(key, f"expected true or false, got {value!r}")
    return value


def _coerce_int(value, key: str, meta: dict) -> int:
    if isinstance(value, bool) or not isinstance(value, int):  # bool is an int subclass: refuse it
        raise ParamError(key, f"expected an integer{_units(meta)}, got {value!r}")
    _check_range(value, meta, key)
    return value


def _coerce_float(value, key: str, meta: dict) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamError(key, f"expected a number{_units(meta)}, got {value!r}")
    value = float(value)
    if math.isnan(value):
        raise ParamError(key, f"expected a number{_units(meta)}, got NaN")
    _check_range(value, meta, key)
    return value


def _coerce_str(value, key: str, meta: dict) -> str:
    if not isinstance(value, str):
        raise ParamError(key, f"expected a string, got {value!r}")
    _check_range(value, {"choices": meta.get("choices")}, key)  # strings have choices, no bounds
    return value


# matched by identity, in this order, as the annotation itself (``tp is int``)
_SCALARS: tuple[tuple[type, typing.Callable[[Any, str, dict], Any]], ...] = (
    (bool, _coerce_bool),
    (int, _coerce_int),
    (float, _coerce_float),
    (str, _coerce_str),
)


def _item_meta(meta: dict) -> dict:
    """Range bounds of a list parameter apply to each item."""
    return {k: v for k, v in meta.items() if k not in ("min_len", "max_len")}


def build_params(cls, raw: dict | None, prefix: str = "params"):
    """Build a ``cls`` dataclass instance from a raw mapping, validating every field.

    ``cls`` (the first argument, a type) is a parameter dataclass, its fields declared with
    :func:`param`. (numpydoc takes a parameter named ``cls`` for the implicit one of a classmethod,
    so it is described here rather than under Parameters.)

    Parameters
    ----------
    raw : dict or None
        The raw TOML table; None is an empty one.
    prefix : str, optional
        Dotted key of the table, for errors; default "params".

    Returns
    -------
    object
        The ``cls`` instance (its ``validate()`` called, if it has one).

    Raises
    ------
    ParamError
        Naming ``prefix.key``: an unknown key, a missing required key, or a value :func:`coerce`
        refuses; naming ``prefix``, an error of the instance's ``validate()``.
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
    """Describe every field of a parameter instance (for `params` listings).

    Parameters
    ----------
    instance : object
        A parameter dataclass instance.

    Returns
    -------
    list of dict
        ``{name, type, units, doc, value}`` per field, ``value`` a plain value (:func:`to_plain`).
    """
    hints = typing.get_type_hints(type(instance))
    out = []
    for f in dataclasses.fields(instance):
        out.append(
            {
                "name": f.name,
                "type": _type_name(hints[f.name]),
                "units": f.metadata.get("units", ""),
                "doc": f.metadata.get("doc", ""),
                "value": to_plain(getattr(instance, f.name)),
            }
        )
    return out


def to_plain(value):
    """Return parameters as plain JSON/msgpack-able values.

    Parameters
    ----------
    value : Any
        A parameter value or instance.

    Returns
    -------
    Any
        The value with dataclasses as dicts and tuples as lists, recursively.
    """
    if dataclasses.is_dataclass(value):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    return value
