"""Arrays in manifests: one declaration, many members.

A ``[[services]]`` table with an ``array`` table is expanded, before anything else is validated, into
members ``NAME.0`` … ``NAME.{n-1}``; each member is the service's table with its own field position in
the parameter ``array.position_param`` (default ``position_arcsec``). Wherever ``NAME.port`` is an input,
it stands for the list ``[NAME.0.port, …]`` (the input must take many sources). A table inside a
parameter list (e.g. a science target) may also carry ``array``; it becomes members named ``name0`` …

Layouts (angles on sky, arcsec; azimuth in degrees from +x towards +y):

- ``ring``: ``count`` points at radius ``ring_radius_arcsec`` from the axis, the first at
  ``start_azimuth_deg``, equally spaced in azimuth;
- ``line``: ``count`` points equally spaced from ``line_start_arcsec`` to ``line_end_arcsec`` (both
  included; one point: the start);
- ``grid``: ``grid_shape = [nx, ny]`` points ``grid_spacing_arcsec`` apart, centred on
  ``grid_centre_arcsec`` (row-major, x fastest);
- ``list``: the explicit ``positions_arcsec = [[x, y], …]``.

A service may also carry ``enabled = false``: it is left out, with every wire from it; a service left
without a source for a required input is left out too, and so is one whose every consumer was left
out (so ``--set dm.enabled=false`` removes the DM, the reconstructor it needs and the WFSs that fed
only the reconstructor). :func:`expand` returns what it removed and why.

Geometry only (no physics): the positions are handed to the stages as parameters, in arcsec as the
manifest gives them; the stages convert them to radians.
"""

from __future__ import annotations

import copy
import math
import re
from typing import Any

from aosim.errors import ManifestError

ARRAY_KEYS = (
    "layout",
    "count",
    "ring_radius_arcsec",
    "start_azimuth_deg",
    "line_start_arcsec",
    "line_end_arcsec",
    "grid_shape",
    "grid_spacing_arcsec",
    "grid_centre_arcsec",
    "positions_arcsec",
    "position_param",
)
LAYOUTS = ("ring", "line", "grid", "list")
_EDGE_RE = re.compile(r"\s*([A-Za-z][\w-]*)\.([A-Za-z_]\w*)(@\d+)?\s*")


def _number(value, file, key, *, positive=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ManifestError(file, key, f"a finite number, got {value!r}")
    if positive and value <= 0:
        raise ManifestError(file, key, f"a number > 0, got {value!r}")
    return float(value)


def _pair(value, file, key) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ManifestError(file, key, f"a pair [x, y] in arcsec, got {value!r}")
    return _number(value[0], file, f"{key}[0]"), _number(value[1], file, f"{key}[1]")


def _count(spec, file, where) -> int:
    n = spec.get("count")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ManifestError(file, f"{where}.count", f"a member count >= 1, got {n!r}")
    return n


def _ring(spec, file, where):
    n = _count(spec, file, where)
    if "ring_radius_arcsec" not in spec:
        raise ManifestError(file, f"{where}.ring_radius_arcsec", "the ring radius (arcsec) of a ring layout")
    r = _number(spec["ring_radius_arcsec"], file, f"{where}.ring_radius_arcsec")
    if r < 0:
        raise ManifestError(file, f"{where}.ring_radius_arcsec", f"a radius >= 0 arcsec, got {r!r}")
    a0 = math.radians(_number(spec.get("start_azimuth_deg", 0.0), file, f"{where}.start_azimuth_deg"))
    return [
        (_clean(r * math.cos(a0 + 2 * math.pi * i / n)), _clean(r * math.sin(a0 + 2 * math.pi * i / n)))
        for i in range(n)
    ]


def _line(spec, file, where):
    n = _count(spec, file, where)
    x0, y0 = _pair(spec.get("line_start_arcsec", [0.0, 0.0]), file, f"{where}.line_start_arcsec")
    if "line_end_arcsec" not in spec and n > 1:
        raise ManifestError(file, f"{where}.line_end_arcsec", "the last point [x, y] (arcsec) of a line layout")
    x1, y1 = _pair(spec.get("line_end_arcsec", [x0, y0]), file, f"{where}.line_end_arcsec")
    f = [i / (n - 1) if n > 1 else 0.0 for i in range(n)]
    return [(_clean(x0 + t * (x1 - x0)), _clean(y0 + t * (y1 - y0))) for t in f]


def _grid(spec, file, where):
    shape = spec.get("grid_shape")
    if (
        not isinstance(shape, (list, tuple))
        or len(shape) != 2
        or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in shape)
    ):
        raise ManifestError(file, f"{where}.grid_shape", f"[nx, ny] with nx, ny >= 1, got {shape!r}")
    step = _number(spec.get("grid_spacing_arcsec"), file, f"{where}.grid_spacing_arcsec", positive=True)
    cx, cy = _pair(spec.get("grid_centre_arcsec", [0.0, 0.0]), file, f"{where}.grid_centre_arcsec")
    nx, ny = shape
    return [
        (_clean(cx + (i - (nx - 1) / 2) * step), _clean(cy + (j - (ny - 1) / 2) * step))
        for j in range(ny)
        for i in range(nx)
    ]


def _list(spec, file, where):
    pts = spec.get("positions_arcsec")
    if not isinstance(pts, (list, tuple)) or not pts:
        raise ManifestError(file, f"{where}.positions_arcsec", "a non-empty list of [x, y] positions (arcsec)")
    return [_pair(p, file, f"{where}.positions_arcsec[{i}]") for i, p in enumerate(pts)]


def _clean(v: float) -> float:
    """Round away the last-bit noise of cos/sin (|v| < 1e-9 arcsec is 0), so printed positions read well."""
    return 0.0 if abs(v) < 1e-9 else round(v, 9)


def field_points(spec: Any, file: str, where: str) -> list[tuple[float, float]]:
    """Return the field positions (arcsec) of an array table.

    Parameters
    ----------
    spec : dict
        The ``array`` table (keys :data:`ARRAY_KEYS`).
    file, where : str
        Manifest file and dotted key of the table, for errors.

    Returns
    -------
    list of tuple of (float, float)
        The ``(x, y)`` field positions in arcsec, one per member, in member order.

    Raises
    ------
    ManifestError
        If the table is not a table, has an unknown key or layout, or a layout key is missing or
        out of range (the error names the file and key).
    """
    if not isinstance(spec, dict):
        raise ManifestError(file, where, f"a table with a layout, one of {list(LAYOUTS)}")
    extra = sorted(set(spec) - set(ARRAY_KEYS))
    if extra:
        raise ManifestError(file, f"{where}.{extra[0]}", f"one of the array keys {list(ARRAY_KEYS)}")
    layout = spec.get("layout")
    if layout not in LAYOUTS:
        raise ManifestError(file, f"{where}.layout", f"one of {list(LAYOUTS)}, got {layout!r}")
    points = {"ring": _ring, "line": _line, "grid": _grid, "list": _list}[layout](spec, file, where)
    if "count" in spec and layout in ("grid", "list") and spec["count"] != len(points):
        raise ManifestError(
            file, f"{where}.count", f"{len(points)} (the {layout} has {len(points)} points), got {spec['count']!r}"
        )
    return points


def _position_param(spec, file, where) -> str:
    name = spec.get("position_param", "position_arcsec")
    if not isinstance(name, str) or not name.isidentifier():
        raise ManifestError(file, f"{where}.position_param", f"a parameter name, got {name!r}")
    return name


# ----------------------------------------------------------------------------- lists inside parameters
def expand_param_lists(params: dict, file: str, where: str) -> dict:
    """Expand every list entry of ``params`` that is a table with an ``array`` key.

    The entry ``{name = "f", array = {...}, ...}`` becomes members ``f0``, ``f1``, … (its own keys,
    with the position in ``array.position_param``).

    Parameters
    ----------
    params : dict
        A service's parameter table; it is not changed.
    file : str
        Manifest file, for errors.
    where : str
        Dotted key of ``params`` in the manifest, for errors.

    Returns
    -------
    dict
        A new mapping: ``params`` with each array entry replaced by its members (positions in arcsec).

    Raises
    ------
    ManifestError
        If an array entry has no ``name`` or a bad ``array`` table.
    """
    out = {}
    for key, value in params.items():
        if isinstance(value, list) and any(isinstance(v, dict) and "array" in v for v in value):
            items = []
            for j, item in enumerate(value):
                if isinstance(item, dict) and "array" in item:
                    items += _param_members(item, file, f"{where}.{key}[{j}]")
                else:
                    items.append(item)
            out[key] = items
        else:
            out[key] = value
    return out


def _param_members(item: dict, file: str, where: str) -> list[dict]:
    spec = item["array"]
    points = field_points(spec, file, f"{where}.array")
    pname = _position_param(spec, file, f"{where}.array")
    base = {k: v for k, v in item.items() if k != "array"}
    name = base.get("name")
    if not isinstance(name, str):
        raise ManifestError(file, f"{where}.name", "a name (members are called name0, name1, ...)")
    return [{**copy.deepcopy(base), "name": f"{name}{i}", pname: [x, y]} for i, (x, y) in enumerate(points)]


# ----------------------------------------------------------------------------- service arrays
def expand_services(services_raw: list, file: str) -> tuple[list, dict[str, list[str]]]:
    """Expand service arrays into members.

    Parameters
    ----------
    services_raw : list of dict
        The manifest's ``[[services]]`` tables, as parsed.
    file : str
        Manifest file, for errors.

    Returns
    -------
    services : list of dict
        The service tables, each array replaced by its members (``name`` ``NAME.i``, the position in
        its parameters, no ``array`` key), with array inputs already widened to member lists.
    arrays : dict of str to list of str
        Array name -> member names.

    Raises
    ------
    ManifestError
        If an ``array`` table or its ``position_param`` is invalid.
    """
    arrays: dict[str, list[str]] = {}
    out: list = []
    for i, sraw in enumerate(services_raw):
        if not isinstance(sraw, dict) or "array" not in sraw:
            out.append(sraw)
            continue
        name = sraw.get("name")
        where = f"services.{name}" if isinstance(name, str) else f"services[{i}]"
        points = field_points(sraw["array"], file, f"{where}.array")
        pname = _position_param(sraw["array"], file, f"{where}.array")
        if not isinstance(sraw.get("params", {}), dict):
            raise ManifestError(file, f"{where}.params", "a table of parameters")
        members = []
        for m, (x, y) in enumerate(points):
            member = copy.deepcopy({k: v for k, v in sraw.items() if k != "array"})
            member["name"] = f"{name}.{m}"
            member["params"] = {**(member.get("params") or {}), pname: [x, y]}
            members.append(member)
        if isinstance(name, str):  # always: the manifest checks every service name before expanding
            arrays[name] = [mm["name"] for mm in members]
        out += members
    if arrays:
        out = [_widen_inputs(s, arrays, file) for s in out]
    return out, arrays


def _widen_inputs(sraw, arrays: dict[str, list[str]], file: str):
    """``ARRAY.port[@d]`` in an input -> the members' ``ARRAY.i.port[@d]``."""
    if not isinstance(sraw, dict) or not isinstance(sraw.get("inputs"), dict):
        return sraw
    inputs = {}
    for port, src in sraw["inputs"].items():
        srcs = src if isinstance(src, list) else [src]
        widened, changed = [], False
        for s in srcs:
            text = s.get("from") if isinstance(s, dict) else s
            m = _EDGE_RE.fullmatch(text) if isinstance(text, str) else None
            if m and m.group(1) in arrays:
                changed = True
                for member in arrays[m.group(1)]:
                    edge = f"{member}.{m.group(2)}{m.group(3) or ''}"
                    widened.append({**s, "from": edge} if isinstance(s, dict) else edge)
            else:
                widened.append(s)
        single = changed and not isinstance(src, list) and len(widened) == 1
        inputs[port] = widened[0] if single else widened
    return {**sraw, "inputs": inputs}


# ----------------------------------------------------------------------------- enabled = false
def prune_disabled(services: list, input_ports, file: str) -> tuple[list, dict[str, str]]:
    """Leave out disabled services, the services that need them and those that fed only them.

    Parameters
    ----------
    services : list of dict
        Expanded service tables.
    input_ports : callable
        ``input_ports(service_table) -> {port: (optional, default_sources)}`` of the service's class.
    file : str
        Manifest file, for errors.

    Returns
    -------
    services : list of dict
        The services kept, their inputs without the wires from those left out.
    removed : dict of str to str
        Name -> why it was left out.

    Raises
    ------
    ManifestError
        If a service's ``enabled`` is not a boolean.
    """
    removed: dict[str, str] = {}
    for s in services:
        enabled = s.get("enabled", True) if isinstance(s, dict) else True
        if not isinstance(enabled, bool):
            raise ManifestError(file, f"services.{s.get('name')}.enabled", f"true or false, got {enabled!r}")
        if not enabled:
            removed[s["name"]] = "enabled = false"
    if not removed:
        return [_drop_enabled_key(s) for s in services], removed
    tables = {s["name"]: s for s in services}
    sources = {name: _sources(s, input_ports(s)) for name, s in tables.items() if name not in removed}
    changed = True
    while changed:
        changed = False
        for name, ports in sources.items():
            if name in removed:
                continue
            why = _needs_removed(ports, removed, input_ports(tables[name]))
            if why is None:
                why = _feeds_only_removed(name, sources, removed)
            if why is not None:
                removed[name] = why
                changed = True
    kept = []
    for name, s in tables.items():
        if name in removed:
            continue
        s = _drop_enabled_key(s)
        s["inputs"] = {
            port: [e for e in srcs if _edge_source(e) not in removed] for port, srcs in sources[name].items()
        }
        kept.append(s)
    return kept, removed


def _drop_enabled_key(s):
    return {k: v for k, v in s.items() if k != "enabled"} if isinstance(s, dict) else s


def _edge_source(e) -> str | None:
    text = e.get("from") if isinstance(e, dict) else e
    m = (
        re.fullmatch(r"\s*([A-Za-z][\w-]*(?:\.\d+)?)\.[A-Za-z_]\w*(?:@\d+)?\s*", text)
        if isinstance(text, str)
        else None
    )
    return m.group(1) if m else None


def _sources(s: dict, ports: dict) -> dict[str, list]:
    raw = s.get("inputs") or {}
    out = {}
    for port, (_optional, default) in ports.items():
        src = raw.get(port, list(default) if isinstance(default, (list, tuple)) else default)
        out[port] = [] if src is None else list(src) if isinstance(src, (list, tuple)) else [src]
    for port, src in raw.items():  # unknown ports stay, for validation to name
        if port not in out:
            out[port] = list(src) if isinstance(src, (list, tuple)) else [src]
    return out


def _needs_removed(ports: dict[str, list], removed: dict, specs: dict) -> str | None:
    for port, srcs in ports.items():
        optional = specs.get(port, (True, None))[0]
        if srcs and not optional and all(_edge_source(e) in removed for e in srcs):
            return f"its required input {port} came only from {', '.join(sorted({str(_edge_source(e)) for e in srcs}))}"
    return None


def _feeds_only_removed(name: str, sources: dict, removed: dict) -> str | None:
    consumers = {
        c
        for c, ports in sources.items()
        for srcs in ports.values()
        for e in srcs
        if _edge_source(e) == name and c != name
    }
    if consumers and consumers <= set(removed):
        return f"it fed only {', '.join(sorted(consumers))}"
    return None
