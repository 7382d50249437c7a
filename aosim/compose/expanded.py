"""The expanded manifest (``aosim check --expanded``): every effective value, as TOML.

Arrays appear as their members, every parameter with its effective value (defaults and ``[shared]``
included), every input with its sources, and the values a ``--set`` changed carry a ``# --set`` comment
(the manifest is compiled twice, with and without the overrides, and the two are compared). Services left
out (``enabled = false``) are listed in a comment with the reason. Array members are named ``NAME.i``,
which a manifest may not use itself, so the output documents a run rather than being loadable as is.
"""

from __future__ import annotations

import dataclasses
import json
import math

from aosim.compose.params import to_plain


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        items = [f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    return json.dumps(str(v))


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def effective_values(manifest) -> dict[str, dict]:
    """Return every effective value of a compiled manifest, by section.

    Parameters
    ----------
    manifest : Manifest
        The compiled manifest (``load_manifest``).

    Returns
    -------
    dict of str to dict
        Section name (``run``, ``bus``, ``hosts.NAME``, ``services.NAME``) -> ``{key: plain value}``
        (a service's section holds ``name``, ``impl``, ``process``, ``host``, ``inputs`` and
        ``params``, parameters with their defaults and ``[shared]`` values).
    """
    out = {"run": to_plain(manifest.run), "bus": to_plain(manifest.bus)}
    for name, h in manifest.hosts.items():
        out[f"hosts.{name}"] = {k: v for k, v in to_plain(h).items() if k != "name"}
    for s in manifest.services:
        out[f"services.{s.name}"] = {
            "name": s.name,
            "impl": s.impl,
            "process": s.process,
            "host": s.host,
            "inputs": {port: [str(e) for e in edges] for port, edges in s.inputs.items()},
            "params": to_plain(s.params) if dataclasses.is_dataclass(s.params) else {},
        }
    return out


def expanded_toml(manifest, base=None) -> str:
    """Return the TOML text of ``manifest`` with every effective value.

    Parameters
    ----------
    manifest : Manifest
        The compiled manifest (overrides applied).
    base : Manifest, optional
        The same file compiled without overrides: values that differ are marked ``# --set``.

    Returns
    -------
    str
        The expanded manifest, as TOML text ending in a newline.
    """
    now = effective_values(manifest)
    before = effective_values(base) if base is not None else now
    lines = [f"# expanded from {manifest.path}"]
    for name, why in manifest.removed.items():
        lines.append(f"# left out: {name} ({why})")
    for array, members in manifest.arrays.items():
        lines.append(f"# array {array}: {', '.join(members)}")
    for section, values in now.items():
        old = before.get(section)
        if section.startswith("services."):
            lines += ["", "[[services]]"]
            for k in ("name", "impl", "process", "host"):
                lines.append(_line(k, values[k], old.get(k) if old else None, old is not None))
            lines.append(_line("inputs", values["inputs"], old.get("inputs") if old else None, old is not None))
            lines.append("[services.params]")
            old_params = old.get("params", {}) if old else {}
            for k, v in values["params"].items():
                lines.append(_line(k, v, old_params.get(k), old is not None and k in old_params))
        else:
            lines += ["", f"[{section}]"]
            for k, v in values.items():
                lines.append(_line(k, v, (old or {}).get(k), old is not None and k in old))
    return "\n".join(lines) + "\n"


def _line(k, v, old, had_old: bool) -> str:
    if isinstance(v, (list, tuple)) and v and all(isinstance(x, dict) for x in v):  # a list of tables: one a line
        text = f"{_key(k)} = [\n  " + ",\n  ".join(_value(x) for x in v) + "]"
    else:
        text = f"# {k} = (unset)" if v is None else f"{_key(k)} = {_value(v)}"
    if not had_old:
        return text + "   # --set (new)"
    if old != v:
        return text + f"   # --set (was {_value(old) if old is not None else 'unset'})"
    return text
