"""An editable manifest for Python (``aosim.load``).

The manifest's tables, read and changed by attribute or by key, validated when it is checked or
simulated.

::

    m = aosim.load("scao-8m")                 # a shipped manifest by name, or a path
    m.run.iterations = 200                    # attribute access ...
    m["services"]["atmos"]["params"]["r0_m"] = 0.12           # ... or mapping access
    m.services.science.params.targets[0].wavelength_m = 2.2e-6
    m.set("recon.gain", 0.3)                  # the paths of --set, short or as errors print them
    m.set("services.atmos.params.layers[0].wind_speed_ms", 5.0)
    m.check()                                 # validate now (ManifestError naming the key)

The document holds the manifest's mapping as TOML gives it (``raw``): what is not written in the
file is not there (a parameter left out takes its stage's default: ``aosim.params(impl)`` lists
them). ``services`` is keyed by service name (and by position). Setting ``None`` removes a key.
"""

from __future__ import annotations

import copy
import html
from pathlib import Path
from typing import TYPE_CHECKING, Any

from aosim.compose.toml_text import dumps, _value

_SECTIONS = ("run", "bus", "hosts", "shared", "services")


def _plain(value):
    """Return what a document stores: plain Python values.

    Numpy scalars and arrays become numbers and lists; the document's own tables and lists their
    contents.
    """
    if isinstance(value, (Table, TableList)):
        return copy.deepcopy(value._data)
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _plain(value.tolist())  # numpy scalar or array
    return value


def _wrap(value, where: str):
    if isinstance(value, dict):
        return Table(value, where)
    if isinstance(value, list):
        return TableList(value, where)
    return value


class _KeysAsAttributes:
    """``obj.key`` reads ``obj[key]`` (private names excepted), an AttributeError when there is none."""

    __slots__ = ()

    if TYPE_CHECKING:  # every subclass defines it

        def __getitem__(self, key) -> Any: ...

    def __getattr__(self, key):
        if key.startswith("_"):
            raise AttributeError(key)
        try:
            return self[key]
        except KeyError as exc:
            raise AttributeError(exc.args[0]) from None


class Table(_KeysAsAttributes):
    """A table of the manifest, by attribute (``t.r0_m``) or key (``t["r0_m"]``).

    Changes go to the document it came from.

    Parameters
    ----------
    data : dict
        The table's mapping inside the document (shared, not copied).
    where : str
        Dotted key of the table, named in error messages.
    """

    __slots__ = ("_data", "_where")

    def __init__(self, data: dict, where: str):
        object.__setattr__(self, "_data", data)
        object.__setattr__(self, "_where", where)

    def __getitem__(self, key):
        if key not in self._data:
            raise KeyError(
                f"{self._where}.{key}: not in the manifest (has: {', '.join(self._data) or 'nothing'}); "
                "a parameter left out takes its default, listed by aosim.params(impl)"
            )
        return _wrap(self._data[key], f"{self._where}.{key}")

    def __setitem__(self, key, value):
        if value is None:
            self._data.pop(key, None)
        else:
            self._data[str(key)] = _plain(value)

    def __delitem__(self, key):
        del self._data[key]

    def __setattr__(self, key, value):
        self[key] = value

    def __contains__(self, key):
        return key in self._data

    def __iter__(self):
        return iter(self._data)

    def __len__(self):
        return len(self._data)

    def keys(self):
        """Return the table's keys as written in the manifest.

        Returns
        -------
        KeysView of str
            A live view of the keys.
        """
        return self._data.keys()

    def items(self):
        """Return the table's ``(key, value)`` pairs, nested tables and lists wrapped.

        Returns
        -------
        list of tuple of (str, Any)
            One pair per key; a nested table is a :class:`Table`, a list a :class:`TableList`.
        """
        return [(k, _wrap(v, f"{self._where}.{k}")) for k, v in self._data.items()]

    def get(self, key, default=None):
        """Return the value of ``key``, or ``default`` when the table has no such key.

        Parameters
        ----------
        key : str
            The key.
        default : Any, optional
            What to return when ``key`` is not written in the table; default None.

        Returns
        -------
        Any
            The value (a nested table as :class:`Table`, a list as :class:`TableList`) or ``default``.
        """
        return self[key] if key in self._data else default

    def to_dict(self) -> dict:
        """Return a deep copy of the table as a plain dict.

        Returns
        -------
        dict
            The table's contents; changing it does not change the document.
        """
        return copy.deepcopy(self._data)

    def __eq__(self, other):
        return self._data == (other._data if isinstance(other, Table) else other)

    def __dir__(self):
        return list(self._data)

    def __repr__(self):
        return f"{self._where}: {self._data!r}"


class TableList:
    """A list of the manifest (``layers``, ``targets``); its tables are :class:`Table` s.

    Parameters
    ----------
    data : list
        The list inside the document (shared, not copied).
    where : str
        Dotted key of the list, named in error messages.
    """

    __slots__ = ("_data", "_where")

    def __init__(self, data: list, where: str):
        self._data, self._where = data, where

    def __getitem__(self, i):
        return _wrap(self._data[i], f"{self._where}[{i}]")

    def __setitem__(self, i, value):
        self._data[i] = _plain(value)

    def __len__(self):
        return len(self._data)

    def __iter__(self):
        return (self[i] for i in range(len(self._data)))

    def append(self, value):
        """Append ``value`` to the list, stored as plain Python values.

        Parameters
        ----------
        value : Any
            The item (numpy scalars and arrays become numbers and lists).
        """
        self._data.append(_plain(value))

    def to_list(self) -> list:
        """Return a deep copy of the list as a plain list.

        Returns
        -------
        list
            The list's contents; changing it does not change the document.
        """
        return copy.deepcopy(self._data)

    def __eq__(self, other):
        return self._data == (other._data if isinstance(other, TableList) else other)

    def __repr__(self):
        return f"{self._where}: {self._data!r}"


class Services(_KeysAsAttributes):
    """The ``[[services]]`` of a manifest, by name or position.

    By name (``m.services.atmos``, ``m.services["atmos"]``) or position (``m.services[0]``);
    iterating gives the service tables in manifest order.

    Parameters
    ----------
    services : list of dict
        The document's ``services`` list (shared, not copied).
    """

    __slots__ = ("_list",)

    def __init__(self, services: list):
        object.__setattr__(self, "_list", services)

    def _find(self, key):
        if isinstance(key, int):
            return self._list[key]
        for s in self._list:
            if isinstance(s, dict) and s.get("name") == key:
                return s
        raise KeyError(f"services.{key}: no such service (has: {', '.join(self.names)})")

    @property
    def names(self) -> list[str]:
        """Names of the services, in manifest order."""
        # (a table without a string name, which validation refuses, has no name to list)
        return [s["name"] for s in self._list if isinstance(s, dict) and isinstance(s.get("name"), str)]

    def __getitem__(self, key):
        s = self._find(key)
        s.setdefault("params", {})  # so that m.services.dm.params.x = ... works when the file has none
        return Table(s, f"services.{s.get('name', key)}")

    def __contains__(self, key):
        return key in self.names

    def __iter__(self):
        return (self[i] for i in range(len(self._list)))

    def __len__(self):
        return len(self._list)

    def __dir__(self):
        return self.names

    def __repr__(self):
        return f"services: {', '.join(self.names)}"


class ManifestDocument:
    """An editable compose manifest.

    ``run``, ``bus``, ``hosts``, ``shared`` (:class:`Table`) and ``services`` (:class:`Services`),
    by attribute or key; :meth:`set` takes the dotted paths of ``--set``; :meth:`check` validates;
    :meth:`to_toml` / :meth:`save` write it back.

    Parameters
    ----------
    raw : dict
        The manifest's mapping as TOML gives it.
    source : Path or None, optional
        The file it was read from (named in error messages), or None (default).
    """

    def __init__(self, raw: dict, source: Path | None = None):
        self.raw = raw
        self.source = Path(source) if source is not None else None

    # --- reading and writing ------------------------------------------------------------------
    @classmethod
    def load(cls, name_or_path) -> "ManifestDocument":
        """Read a manifest file or a shipped manifest by name (``scao-8m``).

        It is not validated yet (an invalid file is reported by :meth:`check` or when simulated),
        except that it must be TOML.

        Parameters
        ----------
        name_or_path : str or Path
            A manifest file, or the name of a shipped manifest.

        Returns
        -------
        ManifestDocument
            The document, its ``source`` the file read.

        Raises
        ------
        ManifestError
            If there is no such file or shipped manifest, or the file is not valid TOML.
        """
        import tomllib

        from aosim.compose.catalogue import resolve_manifest
        from aosim.errors import ManifestError

        path = resolve_manifest(name_or_path)
        try:
            raw = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ManifestError(str(path), "-", f"valid TOML ({exc})") from None
        return cls(raw, path)

    def to_toml(self) -> str:
        """Return the manifest as TOML text.

        Returns
        -------
        str
            The TOML text (comments of the original are not kept).
        """
        return dumps(self.raw)

    def save(self, path) -> Path:
        """Write :meth:`to_toml` to ``path`` (atomically; its folder must exist).

        Parameters
        ----------
        path : str or Path
            The file to write.

        Returns
        -------
        Path
            The path written.
        """
        from aosim.atomic_files import write_text_atomic

        path = Path(path)
        write_text_atomic(path, self.to_toml())
        return path

    def copy(self) -> "ManifestDocument":
        """Return an independent deep copy of the document (same ``source``).

        Returns
        -------
        ManifestDocument
            The copy; changing it does not change this document.
        """
        return ManifestDocument(copy.deepcopy(self.raw), self.source)

    @property
    def file(self) -> str:
        """What error messages name: the source file, or "<manifest>"."""
        return str(self.source) if self.source is not None else "<manifest>"

    # --- access -------------------------------------------------------------------------------
    @property
    def name(self) -> str | None:
        """The run's name (``run.name``), or None when the manifest does not write one."""
        return (self.raw.get("run") or {}).get("name")

    @property
    def services(self) -> Services:
        """The ``[[services]]`` tables, by name or position (created empty when missing)."""
        return Services(self.raw.setdefault("services", []))

    def _section(self, key):
        if key == "services":
            return self.services
        return Table(self.raw.setdefault(key, {}), key)

    def __getattr__(self, key):
        if key in _SECTIONS:
            return self._section(key)
        raise AttributeError(f"{key!r}: a manifest has the sections {', '.join(_SECTIONS)}")

    def __setattr__(self, key, value):
        if key in _SECTIONS:
            self.raw[key] = _plain(value)
        else:
            object.__setattr__(self, key, value)

    def __getitem__(self, key: str):
        """Return a section (``m["run"]``) or any value by dotted path.

        Dotted paths as :meth:`get` takes them: ``m["atmos.r0_m"]``,
        ``m["services.atmos.params.layers[0].height_m"]``.
        """
        if key in _SECTIONS:
            return self._section(key)
        return self.get(key)

    def __setitem__(self, key: str, value):
        if key in _SECTIONS:
            self.raw[key] = _plain(value)
        else:
            self.set(key, value)

    def set(self, path: str, value) -> "ManifestDocument":
        """Set one value by the dotted path ``--set`` takes.

        Parameters
        ----------
        path : str
            The path, short (``atmos.r0_m``) or as errors print it (``services.atmos.params.r0_m``).
        value : Any
            A Python value (numbers, strings, lists, dicts), in the units the key names; not None.

        Returns
        -------
        ManifestDocument
            The document, so calls chain.

        Raises
        ------
        ManifestError
            If ``value`` is None or the path names no service or section.
        """
        from aosim.compose.manifest import apply_overrides
        from aosim.errors import ManifestError

        if value is None:
            raise ManifestError(
                self.file, path, "a value (None cannot be set by path; use del on the table to remove a key)"
            )
        apply_overrides(self.raw, [f"{path}={_value(_plain(value), path)}"], self.file)
        return self

    def update(self, values: dict) -> "ManifestDocument":
        """Call :meth:`set` for each ``{path: value}``.

        Parameters
        ----------
        values : dict of str to Any
            Dotted paths (as :meth:`set` takes them) and their values; None or empty sets nothing.

        Returns
        -------
        ManifestDocument
            The document, so calls chain.
        """
        for path, value in (values or {}).items():
            self.set(path, value)
        return self

    def get(self, path: str):
        """Return the value at a dotted path as written in the manifest.

        Parameters
        ----------
        path : str
            The dotted path, as :meth:`set` takes it.

        Returns
        -------
        Any
            The value; a table as :class:`Table`, a list as :class:`TableList`.

        Raises
        ------
        KeyError
            Naming the path, when it is not written in the manifest.
        """
        from aosim.compose.manifest import override_parts

        parts = override_parts(self.raw, path)
        if parts and parts[0] in ("run", "bus", "shared", "hosts"):
            node, where = self.raw.get(parts[0], {}), parts[:1]
            rest = parts[1:]
        elif parts:
            node = self.services._find(parts[0])
            where, rest = [f"services.{parts[0]}"], parts[1:]
            if rest and rest[0] not in ("params", "impl", "process", "host", "inputs", "name"):
                node = node.get("params", {})  # the short form: SERVICE.PARAM
                where.append("params")
            elif rest and rest[0] == "params":
                node, rest = node.get("params", {}), rest[1:]
                where.append("params")
        else:
            raise KeyError(path)
        for part in rest:
            if isinstance(node, list) and part.isdigit() and int(part) < len(node):
                node = node[int(part)]
            elif isinstance(node, dict) and part in node:
                node = node[part]
            else:
                raise KeyError(
                    f"{'.'.join(where + [part])}: not in the manifest "
                    "(a parameter left out takes its default: aosim.params(impl))"
                )
            where.append(part)
        return _wrap(node, ".".join(where))

    # --- validation ---------------------------------------------------------------------------
    def check(self):
        """Validate as ``aosim check`` does.

        Returns
        -------
        Manifest
            The compiled manifest (of a copy: the document is not changed).

        Raises
        ------
        ManifestError
            Naming the file, the key and what was expected.
        """
        from aosim.compose.manifest import validate_manifest

        return validate_manifest(copy.deepcopy(self.raw), self.file, self.source)

    def describe(self) -> str:
        """Return the graph and placement ``aosim check`` prints (validates first).

        Returns
        -------
        str
            The multi-line description.
        """
        from aosim.compose.graph import describe

        return describe(self.check())

    # --- display ------------------------------------------------------------------------------
    def _service_rows(self):
        for s in self.raw.get("services", []):
            if isinstance(s, dict):
                params = s.get("params") or {}
                yield s.get("name", "?"), s.get("impl", "?"), params

    def __repr__(self) -> str:
        run = self.raw.get("run") or {}
        head = (
            f"Manifest {run.get('name', '?')!r} ({self.file}): "
            f"{run.get('iterations', '?')} iterations, dt {run.get('dt_s', '?')} s, seed {run.get('seed', '?')}"
        )
        lines = [head]
        if self.raw.get("shared"):
            lines.append("  shared: " + ", ".join(f"{k}={v!r}" for k, v in self.raw["shared"].items()))
        for name, impl, params in self._service_rows():
            shown = ", ".join(f"{k}={_short(v)}" for k, v in params.items())
            lines.append(f"  {name:<10} {impl}" + (f"  ({shown})" if shown else ""))
        return "\n".join(lines)

    def _repr_html_(self) -> str:
        run = self.raw.get("run") or {}
        e = html.escape
        rows = "".join(
            f"<tr><td><b>{e(str(name))}</b></td><td><code>{e(str(impl))}</code></td>"
            f"<td>{e(', '.join(f'{k} = {_short(v)}' for k, v in params.items()))}</td></tr>"
            for name, impl, params in self._service_rows()
        )
        shared = ", ".join(f"{k} = {v!r}" for k, v in (self.raw.get("shared") or {}).items())
        return (
            f"<div><b>Manifest {e(str(run.get('name', '?')))}</b> <small>({e(self.file)})</small><br>"
            f"{e(str(run.get('iterations', '?')))} iterations of {e(str(run.get('dt_s', '?')))} s, "
            f"seed {e(str(run.get('seed', '?')))}"
            + (f"; shared: {e(shared)}" if shared else "")
            + "<table><tr><th>service</th><th>impl</th><th>params (as written)</th></tr>"
            + rows
            + "</table></div>"
        )


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"
