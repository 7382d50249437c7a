"""A stage's parameters listed offline, from its ``Params`` dataclass.

Used by ``aosim.params(impl)`` and ``aosim params IMPL``: name, type, units, default, range and
documentation of each, nested tables (a target, a layer) as ``targets[].name``.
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
    """One parameter of a stage, as listed.

    Parameters
    ----------
    name : str
        Dotted name, ``[]`` for each item of a list of tables (``targets[].name``).
    type : str
        The annotation as text (:func:`type_text`).
    units : str
        The declared units ("m", "rad", "arcsec", "s", "" ...).
    default : Any
        The default as a plain value, or None when ``required``.
    required : bool
        Whether the manifest must give it.
    range : str
        The declared range as text (:func:`range_text`), "" if none.
    doc : str
        The declared documentation.
    """

    name: str
    type: str
    units: str
    default: typing.Any
    required: bool
    range: str
    doc: str

    def to_dict(self) -> dict:
        """Return the fields as a dict.

        Returns
        -------
        dict
            ``{name, type, units, default, required, range, doc}``.
        """
        return dataclasses.asdict(self)


class ParamList(list):
    """The parameters of one stage (a list of :class:`ParamInfo`), printed as a table.

    Indexing by a string returns the parameter of that name (KeyError naming the stage's
    parameters when there is none).

    Parameters
    ----------
    impl : str
        The stage, as ``"module:Class"``.
    items : iterable of ParamInfo
        Its parameters.
    """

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
        """Return the parameters' dotted names.

        Returns
        -------
        list of str
            One name per parameter, in listing order.
        """
        return [p.name for p in self]

    def rows(self) -> list[tuple[str, ...]]:
        """Return the table's rows as text.

        Returns
        -------
        list of tuple of str
            ``(name, type, units, default, range, doc)`` per parameter; "-" for no units or range,
            "required" for a required default.
        """
        return [
            (p.name, p.type, p.units or "-", "required" if p.required else _text(p.default), p.range or "-", p.doc)
            for p in self
        ]

    def table(self) -> str:
        """Return the parameters as a text table.

        Returns
        -------
        str
            Columns NAME TYPE UNITS DEFAULT RANGE DOC, one line per parameter after the header.
        """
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
    """Return a field's declared range as text.

    Parameters
    ----------
    meta : dict
        The field's metadata (:func:`aosim.compose.params.param`: ``gt``, ``ge``, ``lt``, ``le``,
        ``choices``, ``min_len``, ``max_len``).

    Returns
    -------
    str
        ``> 0``, ``>= 0, < 1``, ``one of [...]``, ``1–256 entries``; "" when nothing is declared.
    """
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
    """Return a type annotation as short text.

    Parameters
    ----------
    tp : type
        The annotation.

    Returns
    -------
    str
        ``float``, ``list[float]``, ``list[TargetParams]``, ``float | None``.
    """
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else type_text(a) for a in args)
    if origin is not None and args:
        return f"{getattr(origin, '__name__', str(origin))}[{', '.join('...' if a is Ellipsis else type_text(a) for a in args)}]"
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _table_of(tp):
    """Return the dataclass a field holds, or the item dataclass of a list/tuple of tables, else None."""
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
    """Describe every field of the dataclass ``cls``, nested tables flattened.

    ``cls`` (the first argument, a type) is a parameter dataclass (a stage's ``Params``). (numpydoc
    takes a parameter named ``cls`` for the implicit one of a classmethod, so it is described here
    rather than under Parameters.)

    Parameters
    ----------
    prefix : str, optional
        Put before each name (``"targets[]."`` for the items of a list of tables); default "".

    Returns
    -------
    list of ParamInfo
        One per field, each nested table's fields right after it.
    """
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
    """Return the parameters of a stage; nothing runs and nothing is read but the code.

    Parameters
    ----------
    impl : str or type
        An ``impl`` string (``"services.wfs:ShackHartmannWFS"``) or the Stage subclass itself.

    Returns
    -------
    ParamList
        The stage's parameters.

    Raises
    ------
    AosimError
        If ``impl`` is not a Stage subclass or cannot be imported.
    """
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
