"""A stage's parameters listed offline, from its ``Params`` dataclass (``aosim.params(impl)``,
``aosim params IMPL``): name, type, units, default, range and documentation of each, nested tables
(a target, a layer) as ``targets[].name``.
"""

from __future__ import annotations

import dataclasses
import html
import types
import typing

from aosim.compose.params import to_plain
from aosim.errors import AosimError, ManifestError


@dataclasses.dataclass(frozen=True)
class ParamInfo:
    """One parameter: ``name`` (dotted, ``[]`` for each item of a list of tables), ``type``,
    ``units``, ``default`` (plain value, or None when ``required``), ``range`` (text, "" if none),
    ``doc``."""

    name: str
    type: str
    units: str
    default: typing.Any
    required: bool
    range: str
    doc: str

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class ParamList(list):
    """The parameters of one stage (a list of :class:`ParamInfo`), printed as a table."""

    def __init__(self, impl: str, items):
        super().__init__(items)
        self.impl = impl

    def __getitem__(self, key):
        if isinstance(key, str):
            for p in self:
                if p.name == key:
                    return p
            raise KeyError(f"{self.impl} has no parameter {key!r}; it has {', '.join(p.name for p in self)}")
        return super().__getitem__(key)

    def names(self) -> list[str]:
        return [p.name for p in self]

    def rows(self) -> list[tuple[str, ...]]:
        return [
            (p.name, p.type, p.units or "-", "required" if p.required else _text(p.default), p.range or "-", p.doc)
            for p in self
        ]

    def table(self) -> str:
        """A text table: NAME TYPE UNITS DEFAULT RANGE DOC."""
        rows = [("NAME", "TYPE", "UNITS", "DEFAULT", "RANGE", "DOC"), *self.rows()]
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        return "\n".join("  ".join(c.ljust(w) for c, w in zip(r[:5], widths)) + "  " + r[5] for r in rows).rstrip()

    def __repr__(self) -> str:
        return f"{self.impl}\n{self.table()}"

    def _repr_html_(self) -> str:
        e = html.escape
        head = "".join(f"<th>{h}</th>" for h in ("name", "type", "units", "default", "range", "doc"))
        body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in self.rows())
        return f"<div><b>{e(self.impl)}</b><table><tr>{head}</tr>{body}</table></div>"


def _text(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:39] + "…"


def range_text(meta: dict) -> str:
    """``> 0``, ``>= 0, < 1``, ``one of [...]``, ``1–256 entries`` from a field's metadata."""
    parts = [
        f"{op} {meta[key]:g}" if isinstance(meta.get(key), (int, float)) else f"{op} {meta[key]}"
        for key, op in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
        if meta.get(key) is not None
    ]
    if meta.get("choices") is not None:
        parts.append(f"one of {sorted(meta['choices'])}")
    lo, hi = meta.get("min_len"), meta.get("max_len")
    if lo is not None or hi is not None:
        parts.append(
            f"{lo} entries" if lo == hi else f"{lo if lo is not None else 0}–{hi if hi is not None else '∞'} entries"
        )
    return ", ".join(parts)


def type_text(tp) -> str:
    """``float``, ``list[float]``, ``list[TargetParams]``, ``float | None``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else type_text(a) for a in args)
    if origin is not None and args:
        return f"{getattr(origin, '__name__', str(origin))}[{', '.join('...' if a is Ellipsis else type_text(a) for a in args)}]"
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _table_of(tp):
    """The dataclass a field holds, or the item dataclass of a list/tuple of tables, else None."""
    if dataclasses.is_dataclass(tp):
        return tp, ""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (list, tuple) and args and dataclasses.is_dataclass(args[0]):
        return args[0], "[]"
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _table_of(inner[0])
    return None, ""


def describe_class(cls, prefix: str = "") -> list[ParamInfo]:
    """Every field of the dataclass ``cls``, nested tables flattened (``prefix`` before each name)."""
    hints = typing.get_type_hints(cls)
    out: list[ParamInfo] = []
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata)
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.default is not dataclasses.MISSING:
            default = to_plain(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = to_plain(f.default_factory())
        else:  # required
            default = None
        name = f"{prefix}{f.name}"
        out.append(
            ParamInfo(
                name,
                type_text(hints[f.name]),
                meta.get("units", ""),
                default,
                required,
                range_text(meta),
                meta.get("doc", "") or "",
            )
        )
        inner, suffix = _table_of(hints[f.name])
        if inner is not None:
            out += describe_class(inner, f"{name}{suffix}.")
    return out


def stage_params(impl) -> ParamList:
    """The parameters of a stage, given as an ``impl`` string (``"services.wfs:ShackHartmannWFS"``)
    or the class itself; nothing runs and nothing is read but the code."""
    from aosim.compose.manifest import import_impl
    from aosim.stage import Stage

    if isinstance(impl, type):
        if not issubclass(impl, Stage):
            raise AosimError(f"{impl.__name__}: expected a subclass of aosim.Stage")
        return ParamList(f"{impl.__module__}:{impl.__qualname__}", describe_class(impl.Params))
    try:
        cls = import_impl(impl, "aosim params", str(impl))
    except ManifestError as exc:
        raise AosimError(f"{impl}: expected {exc.expected}") from None
    return ParamList(str(impl), describe_class(cls.Params))
