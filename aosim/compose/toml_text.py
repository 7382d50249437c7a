"""Write a manifest mapping back as TOML text (the standard library reads TOML but does not write it).

Only what a manifest holds is supported: tables, arrays, strings, booleans, integers and floats
(numpy scalars are taken as the Python values they hold). ``tomllib.loads(dumps(raw)) == raw`` for
every such mapping (tested on every shipped manifest). A value ``None`` means "not set": its key is
left out, so the parameter takes its default. Comments of the original file are not kept.
"""

from __future__ import annotations

import json
import math
import re

from aosim.errors import AosimError

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def dumps(raw: dict) -> str:
    """Return the TOML text of a manifest mapping.

    Scalar top-level keys first, then one ``[table]`` per top-level table (nested tables inline),
    then ``[[services]]`` with a ``[services.params]`` sub-table each; key order is kept.

    Parameters
    ----------
    raw : dict
        The manifest mapping; a value None is left out (not set).

    Returns
    -------
    str
        The TOML text, ending in a newline.

    Raises
    ------
    AosimError
        Naming the key, when a value is not a TOML value.
    """
    lines: list[str] = []
    tables, arrays = [], []
    for key, value in raw.items():
        if value is None:
            continue
        if isinstance(value, dict):
            tables.append((key, value))
        elif _is_table_array(value):
            arrays.append((key, value))
        else:
            lines.append(f"{_key(key)} = {_value(value, key)}")
    for key, table in tables:
        lines += ["", f"[{_key(key)}]"]
        lines += [f"{_key(k)} = {_value(v, f'{key}.{k}')}" for k, v in table.items() if v is not None]
    for key, items in arrays:
        for i, item in enumerate(items):
            lines += ["", f"[[{_key(key)}]]"]
            subtables = []
            for k, v in item.items():
                if v is None:
                    continue
                if isinstance(v, dict) and k == "params":
                    subtables.append((k, v))
                else:
                    lines.append(f"{_key(k)} = {_value(v, f'{key}[{i}].{k}')}")
            for k, v in subtables:
                lines.append(f"[{_key(key)}.{_key(k)}]")
                lines += [
                    f"{_key(pk)} = {_value(pv, f'{key}[{i}].{k}.{pk}')}" for pk, pv in v.items() if pv is not None
                ]
    return "\n".join(lines).lstrip("\n") + "\n"


def _is_table_array(value) -> bool:
    return isinstance(value, (list, tuple)) and bool(value) and all(isinstance(v, dict) for v in value)


def _key(key) -> str:
    key = str(key)
    return key if _BARE_KEY.match(key) else _string(key)


def _string(text: str) -> str:
    # JSON's escapes (\" \\ \n \t \uXXXX ...) are TOML's; DEL must be escaped in TOML, not in JSON
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _value(value, where: str) -> str:
    """Return the TOML text of ``value`` (one branch per TOML type); ``where`` names it in the error."""
    value = _python_scalar(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _float(value)
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, dict):
        return _inline_table(value, where)
    if isinstance(value, (list, tuple)) or (hasattr(value, "tolist") and not isinstance(value, str)):
        seq = value.tolist() if hasattr(value, "tolist") else value
        return "[" + ", ".join(_value(v, f"{where}[{i}]") for i, v in enumerate(seq)) + "]"
    raise AosimError(
        f"{where}: expected a TOML value (table, list, string, boolean, integer or float), "
        f"got {type(value).__name__} {value!r}"
    )


def _python_scalar(value):
    """Return a numpy scalar (or 0-d array) as the Python value it holds; anything else as it is."""
    if hasattr(value, "item") and not isinstance(value, (list, tuple, dict, str)):
        try:
            return value.item()
        except (TypeError, ValueError):
            pass
    return value


def _float(value: float) -> str:
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return repr(value)  # shortest text that reads back to the same float


def _inline_table(value: dict, where: str) -> str:
    items = [f"{_key(k)} = {_value(v, f'{where}.{k}')}" for k, v in value.items() if v is not None]
    return "{ " + ", ".join(items) + " }" if items else "{}"
