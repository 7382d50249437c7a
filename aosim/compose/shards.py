"""One service over several processes: ``shards = N`` in a manifest.

A service table may say ``shards = N``. The manifest is first validated as written (the service whole,
so its output specs are those of the unsharded stage), then the service is replaced by

* N **members** ``NAME.0 … NAME.N-1``: the same stage class and parameters, each computing part
  ``i`` of ``N`` of the work (``Stage.shard``: a WFS its rows of sub-apertures), with the service's
  inputs. Each is a service like any other: by default in its own process ``NAME.i`` on the service's
  host; ``shard.i.process`` / ``shard.i.host`` in the table, or ``--set NAME.i.process=P``, place it.
  A member draws from the random stream of ``NAME`` (``ServiceSpec.seed_name``), so it draws
  exactly what the unsharded stage draws for its part;
* one **gather** member named ``NAME``, in the service's own ``process`` and ``host``: its inputs are
  the members' outputs, its outputs those of the stage that are published every iteration, with the
  unsharded stage's specs (shape, dtype, units, metadata, ``producer`` = NAME), each made by the
  stage's ``gather`` hook. Consumers of ``NAME.port`` are unchanged. Outputs decimated for viewers
  (``Out(every > 1)``) are not gathered: each member publishes its own part of them.

The stage class says whether and how it shards (``Stage.shard_parts``, ``shard_output_specs``,
``gather``); asking to shard a stage that cannot be, or into more parts than it has, is a manifest
error naming ``services.NAME.shards``. The runtime knows nothing of this: it runs the members and the
gather as ordinary services. Results are bit-identical to the unsharded run (tests/runtime/test_shards.py).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from typing import Any

from aosim.errors import ManifestError
from aosim.stage import In, ShardInfo, Stage

#: keys of a service table read here (taken out before the table is validated)
SHARD_KEYS = ("shards", "shard")
_PROCESS_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,63}(\.\d{1,4})*$")
_MEMBER_KEYS = {"process", "host"}


@dataclasses.dataclass(frozen=True)
class ShardRequest:
    """What a manifest asks of one service: ``count`` members, with optional placements by index.

    Parameters
    ----------
    service : str
        The service's name.
    count : int
        Number of members, 2 … 1024.
    placement : dict of int to dict of str to str
        Member index -> ``{"process": ..., "host": ...}`` (either or both), for the members placed
        explicitly.
    """

    service: str
    count: int
    placement: dict[int, dict[str, str]]


def take_shard_overrides(raw: dict, overrides: list[str], file: str) -> list[str]:
    """Apply the ``--set`` overrides that shard to the raw mapping; return the others.

    The overrides that shard are ``NAME.shards=N``, ``NAME.i.process=P`` and ``NAME.i.host=H``.

    Parameters
    ----------
    raw : dict
        The raw manifest mapping, changed in place.
    overrides : list of str
        The ``--set`` overrides, each ``"key=value"``.
    file : str
        Manifest file, for errors.

    Returns
    -------
    list of str
        The overrides not applied here, in order, for ``apply_overrides``.

    Raises
    ------
    ManifestError
        If a service's ``shard`` is not a table.
    """
    from aosim.compose.manifest import parse_value

    rest = []
    listed = raw.get("services")
    tables = {
        s["name"]: s
        for s in (listed if isinstance(listed, list) else [])
        if isinstance(s, dict) and isinstance(s.get("name"), str)
    }  # the rest: validation's errors
    for item in overrides:
        key, _, text = item.partition("=")
        parts = [p for p in key.strip().split(".") if p]
        svc = tables.get(parts[0]) if parts else None
        if svc is None or len(parts) < 2:
            rest.append(item)
        elif parts[1] == "shards" and len(parts) == 2:
            svc["shards"] = parse_value(text.strip())
        elif parts[1].isdigit() and len(parts) == 3 and parts[2] in _MEMBER_KEYS:
            if "array" in svc:  # an array's members NAME.i are not shards: leave the key to the arrays
                rest.append(item)
                continue
            shard = svc.setdefault("shard", {})
            if not isinstance(shard, dict):
                raise ManifestError(file, f"services.{parts[0]}.shard", "a table of member placements")
            shard.setdefault(parts[1], {})[parts[2]] = parse_value(text.strip())
        else:
            rest.append(item)
    return rest


def take_shards(raw: dict, file: str) -> dict[str, ShardRequest]:
    """Take ``shards`` and ``shard`` out of every service table of ``raw`` (in place), checking them.

    Parameters
    ----------
    raw : dict
        The raw manifest mapping, changed in place.
    file : str
        Manifest file, for errors.

    Returns
    -------
    dict of str to ShardRequest
        The requests by service name (only services asking for more than one member).

    Raises
    ------
    ManifestError
        If ``shards`` is not an integer from 1 to 1024, or a placement is not a table of ``process``
        and ``host`` for a member index below ``shards``.
    """
    requests: dict[str, ShardRequest] = {}
    for i, sraw in enumerate(raw.get("services", []) or []):
        if not isinstance(sraw, dict) or not any(k in sraw for k in SHARD_KEYS):
            continue
        name = sraw.get("name")
        where = f"services.{name}" if isinstance(name, str) else f"services[{i}]"
        count = sraw.pop("shards", 1)
        placement_raw = sraw.pop("shard", {})
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1024:
            raise ManifestError(file, f"{where}.shards", f"an integer number of members from 1 to 1024, got {count!r}")
        if not isinstance(placement_raw, dict):
            raise ManifestError(file, f"{where}.shard", 'a table of member placements, e.g. shard.0.process = "p"')
        placement: dict[int, dict[str, str]] = {}
        for index, table in placement_raw.items():
            key = f"{where}.shard.{index}"
            if not str(index).isdigit() or int(index) >= count > 1:  # shards = 1: whole, placements unused
                raise ManifestError(file, key, f"a member index from 0 to {count - 1} (shards = {count})")
            if not isinstance(table, dict) or set(table) - _MEMBER_KEYS:
                raise ManifestError(file, key, f"a table of {sorted(_MEMBER_KEYS)}")
            for k, v in table.items():
                if not isinstance(v, str) or (k == "process" and not _PROCESS_RE.match(v)):
                    raise ManifestError(file, f"{key}.{k}", "a process group name" if k == "process" else "a host name")
            placement[int(index)] = dict(table)
        if count > 1 and isinstance(name, str):  # (a name that is not a string is refused with the names)
            requests[name] = ShardRequest(name, count, placement)
    return requests


def expand_shards(manifest, requests: dict[str, ShardRequest], file: str):
    """Replace every sharded service of a validated manifest by its members and its gather.

    Then the graph is checked again (order, specs).

    Parameters
    ----------
    manifest : Manifest
        The validated manifest, changed in place.
    requests : dict of str to ShardRequest
        The shard requests (:func:`take_shards`); an array's name stands for each of its members.
    file : str
        Manifest file, for errors.

    Returns
    -------
    Manifest
        ``manifest``, changed in place.

    Raises
    ------
    ManifestError
        Naming ``services.NAME.shards`` (or ``.shard.i.host``): a service left out, a stage that
        cannot be split into that many parts, a member name taken, an unknown host, members whose
        parts do not add up to the whole output, or services on several hosts without
        ``bus.port_base``.
    """
    if not requests:
        return manifest
    from aosim.compose.graph import check_graph
    from aosim.compose.manifest import Edge, ServiceSpec

    whole_specs = manifest.specs
    names = {s.name for s in manifest.services}
    arrays = getattr(manifest, "arrays", {}) or {}  # a service array's members NAME.i shard alike
    for name in list(requests):
        if name not in names:
            members = [m for m in arrays.get(name, []) if m in names]
            if not members:
                raise ManifestError(file, f"services.{name}.shards", "a service that runs (it was left out)")
            array_req = requests.pop(name)
            requests.update({m: dataclasses.replace(array_req, service=m) for m in members})
    services = []
    for s in manifest.services:
        req = requests.get(s.name)
        if req is None:
            services.append(s)
            continue
        where = f"services.{s.name}"
        parts = int(s.cls.shard_parts(s.params))
        if parts <= 0:
            raise ManifestError(
                file,
                f"{where}.shards",
                f"no shards (or shards = 1): {s.cls.__name__} cannot be split "
                "over processes with these parameters (its stage's shard_parts is 0)",
            )
        if req.count > parts:
            raise ManifestError(
                file,
                f"{where}.shards",
                f"at most {parts} ({s.cls.__name__} with these parameters splits into {parts} parts), got {req.count}",
            )
        for index in range(req.count):
            if f"{s.name}.{index}" in names:
                raise ManifestError(
                    file, f"{where}.shards", f"member names that are free; a service {s.name}.{index} exists already"
                )
            place = req.placement.get(index, {})
            host = place.get("host", s.host)
            if host not in manifest.hosts:
                raise ManifestError(file, f"{where}.shard.{index}.host", f"one of the hosts {sorted(manifest.hosts)}")
            services.append(
                ServiceSpec(
                    f"{s.name}.{index}",
                    s.impl,
                    shard_class(s.cls, ShardInfo(s.name, index, req.count)),
                    copy.deepcopy(s.params),  # its own: a live change to one member is that member's
                    {p: list(e) for p, e in s.inputs.items()},
                    place.get("process", f"{s.name}.{index}"),
                    host,
                    seed_name=s.name,
                )
            )
        gathered = {p: out for p, out in s.cls.outputs.items() if out.every == 1}
        inputs = {p: [Edge(f"{s.name}.{i}", p) for i in range(req.count)] for p in gathered}
        services.append(
            ServiceSpec(
                s.name,
                s.impl,
                gather_class(s.cls, {p: whole_specs[s.name][p] for p in gathered}),
                copy.deepcopy(s.params),
                inputs,
                s.process,
                s.host,
            )
        )
    manifest.services = services
    check_graph(manifest, file)
    for req in requests.values():
        _check_parts(manifest, req, file)
    if len(manifest.hosts) > 1 and manifest.bus.port_base == 0 and len({s.host for s in services}) > 1:
        raise ManifestError(file, "bus.port_base", "a fixed port base (> 0) when services span several hosts")
    return manifest


def _check_parts(manifest, req: ShardRequest, file: str) -> None:
    """Check that the members' parts of each gathered output add up to the whole (shard specs are sane)."""
    gather = manifest.service(req.service)
    for port, whole in manifest.specs[req.service].items():
        parts = [manifest.specs[f"{req.service}.{i}"][port] for i in range(req.count)]
        if any(p.dtype != whole.dtype for p in parts) or sum(math.prod(p.shape) for p in parts) != math.prod(
            whole.shape
        ):
            raise ManifestError(
                file,
                f"services.{req.service}.shards",
                f"a stage whose shards add up to its output {port!r} ({whole.dtype}{list(whole.shape)}); "
                f"{gather.cls.parent.__name__}.shard_output_specs gives "
                + ", ".join(f"{p.dtype}{list(p.shape)}" for p in parts),
            )


_SHARD_CLASSES: dict[tuple, type] = {}


def shard_class(parent: type[Stage], shard: ShardInfo) -> type[Stage]:
    """Return the class of one member: ``parent`` computing part ``shard``.

    It is the same class for the same arguments, in every process.

    Parameters
    ----------
    parent : type of Stage
        The sharded stage class.
    shard : ShardInfo
        Which part the member computes.

    Returns
    -------
    type of Stage
        A subclass of ``parent`` whose instances have ``shard`` set; its output specs are the
        parent's ``shard_output_specs``.
    """
    key = (parent, shard)
    cls = _SHARD_CLASSES.get(key)
    if cls is None:

        def output_specs(c, params, run, input_specs):
            return parent.shard_output_specs(params, run, input_specs, shard)

        cls = type(
            f"{parent.__name__}Shard{shard.index}",
            (parent,),
            {
                "__module__": __name__,
                "__qualname__": f"{parent.__qualname__}[shard {shard.index}/{shard.count}]",
                "shard": shard,
                "output_specs": classmethod(output_specs),
                "parent": parent,
            },
        )
        _SHARD_CLASSES[key] = cls
    return cls


class Gather(Stage):
    """The member that publishes a sharded service's whole outputs (see the module doc).

    Subclassed per stage class by :func:`gather_class`: ``parent`` is the sharded stage class,
    ``whole_specs`` the unsharded outputs' specs it publishes; ``step`` hands each port's parts,
    in shard order, to ``parent.gather``.

    Parameters
    ----------
    name : str
        The service's name (the gather member is named like the sharded service).
    params : Any
        The sharded stage's parameters.
    run : RunInfo
        The run's settings.
    """

    parent: type[Stage] = Stage
    whole_specs: dict = {}

    @classmethod
    def output_specs(cls, params, run, input_specs):
        return {port: dataclasses.replace(spec, meta=dict(spec.meta)) for port, spec in cls.whole_specs.items()}

    def step(self, k: int, **parts) -> dict[str, Any]:
        return {port: self.parent.gather(self.params, port, frames) for port, frames in parts.items()}


def gather_class(parent: type[Stage], whole_specs: dict) -> type[Stage]:
    """Return a gather class of ``parent`` publishing ``whole_specs``.

    It is made anew for each manifest (the specs belong to it).

    Parameters
    ----------
    parent : type of Stage
        The sharded stage class.
    whole_specs : dict of str to PortSpec
        Output port -> the unsharded output's spec, for every gathered output.

    Returns
    -------
    type of Stage
        A :class:`Gather` subclass with a ``many`` input and an output per port of ``whole_specs``.
    """
    return type(
        f"{parent.__name__}Gather",
        (Gather,),
        {
            "__module__": __name__,
            "__qualname__": f"Gather[{parent.__qualname__}]",
            "parent": parent,
            "whole_specs": dict(whole_specs),
            "Params": parent.Params,
            # a live change to the service is made on every member and on the gather alike (the
            # client fans it out), so that `get` on the service reads what the members use
            "live_params": parent.live_params,
            "inputs": {p: In(many=True, doc=f"the members' parts of {p}") for p in whole_specs},
            "outputs": {p: parent.outputs[p] for p in whole_specs},
        },
    )
