"""Compose manifests (TOML): run settings, bus, hosts, shared parameters and a service list.

Everything is validated before any process starts; every error is a ManifestError naming the file,
the dotted key and what was expected. See the README for the format.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import sys
import re
import tomllib
from pathlib import Path
from typing import Any

from aosim.errors import ManifestError, ParamError
from aosim.compose.arrays import ARRAY_KEYS, expand_param_lists, expand_services, prune_disabled
from aosim.compose.params import build_params
from aosim.stage import Stage

_NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,63}$")
_MEMBER_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,63}(\.\d{1,4})?$")  # a name, or an array member NAME.i


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """The ``[run]`` table: the run's name, seed, time step, length and start-up/stall limits.

    Parameters
    ----------
    name : str
        The run's name (letters, digits, ``-``, ``_``; at most 64), also the bus name of the run.
    seed : int, default 0
        The run's seed; each service draws from its own child stream, spawned by name.
    dt_s : float, default 0.002
        Seconds per iteration (> 0).
    iterations : int, default 100
        Iterations of the loop (>= 0).
    checkpoint_every : int, default 0
        Iterations between ``checkpoint()`` calls; 0: only at the end.
    start_timeout_s : float or None, default None
        Bound on the start-up wait, in seconds; None: as long as all are alive (docs/startup.md).
    setup_silence_s : float, default 60.0
        Seconds a participant may stay silent while setting up before it is an error.
    preload : bool, default True
        Fork local workers from a process that imported once (zygote.py).
    stall_timeout_s : float, default 300.0
        Seconds after which a process that finishes no iteration (not held, not done) stops the
        run, named "not responding" or "gone" (runtime/watchdog.py); 0: off.
    """

    name: str
    seed: int = 0
    dt_s: float = 0.002
    iterations: int = 100
    checkpoint_every: int = 0  # iterations between checkpoint() calls; 0: only at the end
    start_timeout_s: float | None = (
        None  # bound on the start-up wait; unset: as long as all are alive (docs/startup.md)
    )
    setup_silence_s: float = 60.0  # a participant silent this long while setting up is an error
    preload: bool = True  # local workers forked from a process that imported once (zygote.py)
    # a process that finishes no iteration for this long (not held, not done) stops the run, named
    # "not responding" or "gone" (runtime/watchdog.py); 0: off. 300 s is 50 times the slowest
    # iteration shipped (elt-42m, ~6 s on 2 cores), so load alone does not reach it
    stall_timeout_s: float = 300.0


@dataclasses.dataclass(frozen=True)
class BusSettings:
    """The ``[bus]`` table: transports, flow control, ports and who may join the run's bus.

    Parameters
    ----------
    shm : bool, default True
        Zenoh shared-memory transport between local processes.
    shm_pool_mib : int, default 64
        Zenoh SHM pool per publishing process, in MiB (>= 1).
    lane : bool, default True
        Runtime-owned zero-copy lane for large local frames.
    lane_threshold_bytes : int, default 65536
        Frames of at least this many bytes between local processes take the lane.
    lane_slots : int, default 8
        Slots per lane (at least ``window + 2``).
    window : int, default 4
        How many iterations a producer may run ahead of its consumers (>= 1).
    port_base : int, default 0
        First port of the participants' listeners; 0: free ports picked at launch (one host only).
    listen_address : str, default "127.0.0.1"
        Address the participants listen on when every service runs on one host (several hosts:
        each host's ``address``).
    lease_ms : int, default 10000
        Zenoh lease in milliseconds: a peer silent this long loses its link.
    view_interval_s : float, default 0.5
        Seconds between frames of a large output to viewers (small ones are batched this often).
    auth : bool, default True
        Zenoh user/password authentication with a per-run credential and access control
        (docs/security.md).
    tls : bool, default False
        TLS with certificates checked both ways.
    tls_ca : str, default ""
        The CA certificate file.
    tls_certificate : str, default ""
        This host's certificate file.
    tls_private_key : str, default ""
        This host's private key file.
    isolate_participants : bool, default False
        Each participant puts only on its own keys: a certificate per participant from a CA made
        at launch, mutual TLS on every link, Zenoh access control by certificate name (one host;
        docs/security.md).

    Notes
    -----
    In the TLS paths ``"{host}"`` is replaced by the manifest's host name; relative paths are
    relative to the manifest.
    """

    shm: bool = True  # Zenoh shared-memory transport between local processes
    shm_pool_mib: int = 64  # Zenoh SHM pool per publishing process
    lane: bool = True  # runtime-owned zero-copy lane for large local frames
    lane_threshold_bytes: int = 65536
    lane_slots: int = 8
    window: int = 4  # how many iterations a producer may run ahead of its consumers
    port_base: int = 0  # 0: free ports picked at launch (one host only)
    listen_address: str = "127.0.0.1"
    lease_ms: int = 10000
    # large outputs reach viewers at most this often (2 Hz), small ones are batched this often; every
    # image a viewer logs costs the run (bench/RESULTS.md §4): 5 Hz cost two viewers ~5.4 % with one
    # process per service on 2 cores, 2 Hz ~3.2 %
    view_interval_s: float = 0.5
    # who may join the run's bus (docs/security.md): Zenoh user/password authentication with a
    # per-run credential and access control; TLS with certificates checked both ways ("{host}" in a
    # path is replaced by the manifest's host name; relative paths are relative to the manifest)
    auth: bool = True
    tls: bool = False
    tls_ca: str = ""
    tls_certificate: str = ""
    tls_private_key: str = ""
    # each participant writes only its own keys: a certificate per participant from a CA made at
    # launch, mutual TLS on every link, Zenoh access control by certificate name (docs/security.md)
    isolate_participants: bool = False


@dataclasses.dataclass(frozen=True)
class HostSettings:
    """One ``[hosts.NAME]`` table.

    Parameters
    ----------
    name : str
        The host's name in the manifest.
    address : str, default "127.0.0.1"
        The host's network address.
    """

    name: str
    address: str = "127.0.0.1"


@dataclasses.dataclass(frozen=True)
class Edge:
    """A wire from ``source``'s output ``port`` to an input.

    Parameters
    ----------
    source : str
        The publishing service (an array member: ``NAME.i``).
    port : str
        Its output port.
    delay : int, default 0
        Delay in iterations (>= 0): iteration k reads the source's iteration k − delay.
    """

    source: str
    port: str
    delay: int = 0

    def __str__(self) -> str:
        return f"{self.source}.{self.port}" + (f"@{self.delay}" if self.delay else "")


@dataclasses.dataclass
class ServiceSpec:
    """One validated service: its implementation, parameters, inputs and placement.

    Parameters
    ----------
    name : str
        The service's name (an array member: ``NAME.i``).
    impl : str
        The implementation as written, ``"module:Class"``.
    cls : type
        The Stage subclass ``impl`` names (None in a process part for services of other processes).
    params : Any
        The stage's ``Params`` dataclass instance (None in a process part, as ``cls``).
    inputs : dict of str to list of Edge
        Input port -> its sources.
    process : str
        The process group it runs in.
    host : str
        The host it runs on.
    seed_name : str or None, default None
        Whose random stream it draws (a shard: its service's); None: its own name.
    """

    name: str
    impl: str
    cls: type
    params: Any
    inputs: dict[str, list[Edge]]
    process: str
    host: str
    seed_name: str | None = None  # whose random stream it draws (a shard: its service's); None: its own name


@dataclasses.dataclass
class Manifest:
    """A validated, compiled manifest (:func:`load_manifest`).

    :func:`aosim.compose.graph.check_graph` also sets ``order`` (the execution order, list of service
    names) and ``specs`` (service -> output port -> PortSpec) on the instance.

    Parameters
    ----------
    path : Path
        The manifest file.
    run : RunSettings
        The ``[run]`` settings.
    bus : BusSettings
        The ``[bus]`` settings.
    hosts : dict of str to HostSettings
        Host name -> its settings.
    services : list of ServiceSpec
        The services, in manifest order (arrays expanded, disabled ones left out).
    raw : dict
        The raw mapping validated (after ``--set``).
    arrays : dict of str to list of str, optional
        Array name -> member names.
    removed : dict of str to str, optional
        Service left out -> why.
    """

    path: Path
    run: RunSettings
    bus: BusSettings
    hosts: dict[str, HostSettings]
    services: list[ServiceSpec]
    raw: dict
    arrays: dict[str, list[str]] = dataclasses.field(default_factory=dict)  # array name -> member names
    removed: dict[str, str] = dataclasses.field(default_factory=dict)  # service left out -> why

    def service(self, name: str) -> ServiceSpec:
        """Return the service called ``name``.

        Parameters
        ----------
        name : str
            A service name.

        Returns
        -------
        ServiceSpec
            The service.

        Raises
        ------
        KeyError
            If there is no such service.
        """
        for s in self.services:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def processes(self) -> dict[str, list[str]]:
        """Process group -> service names, in manifest order."""
        groups: dict[str, list[str]] = {}
        for s in self.services:
            groups.setdefault(s.process, []).append(s.name)
        return groups

    def process_host(self, process: str) -> str:
        """Return the host that process group ``process`` runs on.

        Parameters
        ----------
        process : str
            A process group of the manifest.

        Returns
        -------
        str
            The host's name.
        """
        return next(s.host for s in self.services if s.process == process)


_TOP_KEYS = {"run", "bus", "hosts", "shared", "services"}
_SERVICE_KEYS = {"name", "impl", "params", "inputs", "process", "host", "array", "enabled"}


def _settings(cls, raw, file, section):
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ManifestError(file, section, "a table")
    try:
        return build_params(cls, raw, section)
    except ParamError as exc:
        raise ManifestError(file, exc.key, exc.expected) from None


def parse_edge(text: Any, file, key) -> Edge:
    """Parse "service.port" or "service.port@delay" (or a table {from=..., delay=...}).

    Parameters
    ----------
    text : str or dict
        The source as written: a string, or a table ``{from = "service.port", delay = N}``.
    file : str
        Manifest file, for errors.
    key : str
        Dotted key of the source, for errors.

    Returns
    -------
    Edge
        The wire, its delay in iterations (0 when not given).

    Raises
    ------
    ManifestError
        If the source is not of that form or the delay is not an integer >= 0.
    """
    delay = 0
    if isinstance(text, dict):
        extra = set(text) - {"from", "delay"}
        if extra or "from" not in text:
            raise ManifestError(file, key, 'a source "service.port" or a table {from = "service.port", delay = N}')
        delay = text.get("delay", 0)
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ManifestError(file, f"{key}.delay", "an integer number of iterations >= 0")
        text = text["from"]
    if not isinstance(text, str):
        raise ManifestError(file, key, 'a source string "service.port[@delay]"')
    m = re.fullmatch(r"([A-Za-z][\w-]*(?:\.\d+)?)\.([A-Za-z_]\w*)(?:@(\d+))?", text.strip())
    if not m:
        raise ManifestError(file, key, f'a source "service.port[@delay]", got {text!r}')
    return Edge(m.group(1), m.group(2), int(m.group(3)) if m.group(3) else delay)


SHIPPED_STAGES = "services"  # "services.wfs:ShackHartmannWFS" names a stage shipped as aosim.services.wfs


def impl_module(module_name: str) -> str:
    """Return the module to import for the module part of an ``impl``.

    The shipped stages' short names (``services.X``) are ``aosim.services.X``, never a folder
    ``services/`` beside the manifest.

    Parameters
    ----------
    module_name : str
        The part of ``impl`` before the colon.

    Returns
    -------
    str
        The module's import name.
    """
    if module_name == SHIPPED_STAGES or module_name.startswith(SHIPPED_STAGES + "."):
        return "aosim." + module_name
    return module_name


def import_impl(impl: str, file, key) -> type[Stage]:
    """Import "package.module:Class" and check it is a Stage.

    Parameters
    ----------
    impl : str
        The implementation, ``"module:Class"`` (``services.X`` is ``aosim.services.X``).
    file : str
        Manifest file, for errors.
    key : str
        Dotted key of ``impl``, for errors.

    Returns
    -------
    type of Stage
        The class.

    Raises
    ------
    ManifestError
        If ``impl`` is not ``"module:Class"``, the module fails to import, has no such class, or the
        class is not a Stage subclass.
    """
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())  # a user's own implementation next to their manifest, as `python -m` would
    if not isinstance(impl, str) or ":" not in impl:
        raise ManifestError(file, key, f'an implementation "module:Class", got {impl!r}')
    module_name, _, attr = impl.partition(":")
    try:
        module = importlib.import_module(impl_module(module_name))
    except Exception as exc:  # any import failure of user code is a manifest error
        raise ManifestError(
            file, key, f"an importable module; importing {module_name!r} failed: {type(exc).__name__}: {exc}"
        ) from None
    cls = getattr(module, attr, None)
    if cls is None:
        raise ManifestError(file, key, f"a class {attr!r} in module {module_name!r}; it has none")
    if not (isinstance(cls, type) and issubclass(cls, Stage)):
        raise ManifestError(file, key, f"a subclass of aosim.stage.Stage; {impl} is not")
    return cls


def parse_value(text: str):
    """Parse a command-line value as TOML ("0.1" -> 0.1, "[1, 2]" -> [1, 2], "true" -> True).

    ``--set name=h`` and ``aosim ctl set`` both use this.

    Parameters
    ----------
    text : str
        The value as typed.

    Returns
    -------
    Any
        The TOML value; text that is not a TOML value is taken as a string.
    """
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict, overrides: list[str], file) -> dict:
    """Apply ``--set key=value`` overrides to the raw manifest mapping (in place; returned).

    Keys: ``run.x``, ``bus.x``, ``shared.x``, ``hosts.h.x``, or ``SERVICE.param[.sub|.index...]``,
    ``SERVICE.impl|process|host``, ``SERVICE.inputs.port``, or any path an error prints
    (``services.SERVICE.params.param[0].sub``: see :func:`override_parts`). Values are TOML values ("0.1", "[1,2]",
    "true"); anything else is taken as a string.

    Parameters
    ----------
    raw : dict
        The raw manifest mapping, changed in place.
    overrides : list of str
        The overrides, each ``"key=value"``.
    file : str
        Manifest file, for errors.

    Returns
    -------
    dict
        ``raw``, with the overrides applied.

    Raises
    ------
    ManifestError
        If an override is not ``key=value``, its path names no section or service, or a path step
        is neither a table nor a list (or an index is out of range).
    """
    for item in overrides:
        if "=" not in item:
            raise ManifestError(file, item, "an override of the form key=value")
        key, _, text = item.partition("=")
        key = key.strip()
        parts = override_parts(raw, key)
        if len(parts) < 2:
            raise ManifestError(file, key, "a dotted path such as run.iterations or atmos.r0_m")
        value = parse_value(text.strip())
        if parts[0] in ("run", "bus", "shared", "hosts"):
            target = raw.setdefault(parts[0], {})
            path = parts[1:]
        else:
            services = raw.get("services", [])
            svc = next((s for s in services if isinstance(s, dict) and s.get("name") == parts[0]), None)
            if svc is None:
                raise ManifestError(file, key, f"run/bus/shared/hosts or a service name; no service {parts[0]!r}")
            if parts[1] in _SERVICE_KEYS - {"array"} and len(parts) == 2:  # a whole key of the service (params too)
                svc[parts[1]] = value
                continue
            if "array" in svc and (parts[1] == "array" or parts[1] in ARRAY_KEYS):
                # lgs.ring_radius_arcsec=250 or lgs.array.count=3: the array's layout, for every member
                if not isinstance(svc["array"], dict):
                    raise ManifestError(file, key, f"services.{parts[0]}.array to be a table")
                _set_path(svc["array"], parts[2:] if parts[1] == "array" else parts[1:], value, file, key)
                continue
            if "array" in svc and parts[1].isdigit():
                raise ManifestError(
                    file,
                    key,
                    f"a key of the whole array {parts[0]!r} (its members "
                    f"{parts[0]}.0, ... are made from one table): {parts[0]}.PARAM, "
                    f"{parts[0]}.ring_radius_arcsec or {parts[0]}.array.KEY",
                )
            if parts[1] == "params":
                parts = parts[1:]
            target = svc.setdefault("params", {})
            if parts[1] == "inputs":
                target = svc.setdefault("inputs", {})
                path = parts[2:]
            else:
                path = parts[1:]
        _set_path(target, path, value, file, key)
    return raw


def override_parts(raw: dict, key: str) -> list[str]:
    """Return the parts of an override path, in the short form ``apply_overrides`` takes.

    Either form is accepted: the short one (``atmos.r0_m``, ``atmos.layers.0.wind_speed_ms``) or the
    one errors print (``services.atmos.params.r0_m``, ``services.atmos.params.layers[0].wind_speed_ms``,
    ``services[0].impl``): ``[N]`` is ``.N``, and a leading ``services.NAME`` or ``services[I]``
    (when it names a service of the manifest) is the service itself.

    Parameters
    ----------
    raw : dict
        The raw manifest mapping (for its service names).
    key : str
        The dotted path.

    Returns
    -------
    list of str
        The path's parts, the first a section or service name.
    """
    parts = [p for p in re.sub(r"\[(\d+)\]", r".\1", key).split(".") if p]
    if len(parts) >= 3 and parts[0] == "services":
        services = [s for s in raw.get("services", []) if isinstance(s, dict)]
        names = [s.get("name") for s in services]
        name = names[int(parts[1])] if parts[1].isdigit() and int(parts[1]) < len(services) else None
        if isinstance(name, str):
            return [name, *parts[2:]]
        if parts[1] in names:
            return parts[1:]
    return parts


def _set_path(target, path, value, file, key):
    for i, part in enumerate(path):
        last = i == len(path) - 1
        if isinstance(target, list):
            if not part.isdigit() or int(part) >= len(target):
                raise ManifestError(file, key, f"an index below {len(target)} at {part!r}")
            if last:
                target[int(part)] = value
            else:
                target = target[int(part)]
        elif isinstance(target, dict):
            if last:
                target[part] = value
            else:
                target = target.setdefault(part, {})
        else:
            raise ManifestError(file, key, f"a table or list at {part!r}")


def load_manifest(path: str | Path, overrides: list[str] | None = None) -> Manifest:
    """Read, override and validate a manifest.

    Parameters
    ----------
    path : str or Path
        A manifest file, or the name of a shipped one (see :mod:`aosim.compose.catalogue`).
    overrides : list of str, optional
        ``--set`` overrides, each ``"key=value"`` (:func:`apply_overrides`; ``SERVICE.shards=N`` too).

    Returns
    -------
    Manifest
        The validated manifest, ``shards = N`` services expanded into members.

    Raises
    ------
    ManifestError
        On the first problem, naming the file, the key and what was expected.
    """
    from aosim.compose.catalogue import resolve_manifest

    path = resolve_manifest(path)
    file = str(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ManifestError(file, "-", "an existing manifest file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(file, "-", f"valid TOML ({exc})") from None
    from aosim.compose.shards import expand_shards, take_shard_overrides, take_shards

    apply_overrides(raw, take_shard_overrides(raw, overrides or [], file), file)
    requests = take_shards(raw, file)  # `shards = N`: validated whole, then expanded into members
    return expand_shards(validate_manifest(raw, file, path), requests, file)


def validate_manifest(raw: dict, file: str, path: Path | None = None) -> Manifest:
    """Validate a raw manifest mapping (after ``--set``) and compile it into a :class:`Manifest`.

    In order: the sections, ``[run]``, ``[bus]``, ``[hosts]``, the service list (arrays expanded into
    members, disabled services left out, then every service's implementation, parameters, inputs and
    placement), the graph (wiring, cycles, output specs).

    Parameters
    ----------
    raw : dict
        The raw manifest mapping (after ``--set``).
    file : str
        Manifest file, for errors.
    path : Path or None, optional
        The manifest file the :class:`Manifest` records; default ``Path(file)``.

    Returns
    -------
    Manifest
        The compiled manifest.

    Raises
    ------
    ManifestError
        On the first problem, naming the file, the key and what was expected.
    """
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise ManifestError(file, unknown[0], f"one of the sections {sorted(_TOP_KEYS)}")
    run = _validate_run(raw, file)
    bus = _validate_bus(raw, file)
    hosts = _validate_hosts(raw, file)
    shared = raw.get("shared", {})
    if not isinstance(shared, dict):
        raise ManifestError(file, "shared", "a table of parameters shared by every service")
    tables, arrays, removed = _service_tables(raw, file)
    services = [_validate_service(sraw, shared, hosts, file) for sraw in tables]
    manifest = Manifest(path or Path(file), run, bus, hosts, services, raw, arrays, removed)
    from aosim.compose.plausibility import check_sizes  # before any stage computes (and allocates) its shapes

    check_sizes(manifest, file)
    from aosim.compose.graph import check_graph  # graph checks need the services list

    check_graph(manifest, file)
    if len(hosts) > 1 and bus.port_base == 0:
        used = {s.host for s in services}
        if len(used) > 1:
            raise ManifestError(file, "bus.port_base", "a fixed port base (> 0) when services span several hosts")
    return manifest


def _validate_run(raw: dict, file: str) -> RunSettings:
    if "run" not in raw:
        raise ManifestError(file, "run", "a [run] table with at least name")
    run = _settings(RunSettings, raw.get("run"), file, "run")
    if not _NAME_RE.match(run.name):
        raise ManifestError(file, "run.name", "a name of letters, digits, '-' or '_' (≤ 64)")
    if run.dt_s <= 0:
        raise ManifestError(file, "run.dt_s", "a time step > 0 s")
    if run.iterations < 0:
        raise ManifestError(file, "run.iterations", "an iteration count >= 0")
    if run.checkpoint_every < 0:
        raise ManifestError(file, "run.checkpoint_every", "an iteration count >= 0")
    for key, value in (("start_timeout_s", run.start_timeout_s), ("setup_silence_s", run.setup_silence_s)):
        if value is not None and not (0 < value < float("inf")):  # NaN fails both comparisons
            raise ManifestError(
                file,
                f"run.{key}",
                f"a finite number of seconds > 0, got {value!r}"
                + (
                    " (leave start_timeout_s out to wait as long as participants are alive)"
                    if key == "start_timeout_s"
                    else ""
                ),
            )
    if not (run.stall_timeout_s == 0 or 0 < run.stall_timeout_s < float("inf")):
        raise ManifestError(
            file,
            "run.stall_timeout_s",
            f"a finite number of seconds > 0, or 0 for no stall watchdog, got {run.stall_timeout_s!r}",
        )
    return run


def _validate_bus(raw: dict, file: str) -> BusSettings:
    bus = _settings(BusSettings, raw.get("bus"), file, "bus")
    if bus.window < 1:
        raise ManifestError(file, "bus.window", "a run-ahead window >= 1 iteration")
    if bus.lane_slots < bus.window + 2:
        raise ManifestError(file, "bus.lane_slots", f"at least bus.window + 2 = {bus.window + 2} slots")
    if bus.shm_pool_mib < 1:
        raise ManifestError(file, "bus.shm_pool_mib", "a pool size >= 1 MiB")
    return bus


def _validate_hosts(raw: dict, file: str) -> dict[str, HostSettings]:
    hosts_raw = raw.get("hosts", {"local": {}})
    if not isinstance(hosts_raw, dict) or not hosts_raw:
        raise ManifestError(file, "hosts", 'a table of hosts, e.g. [hosts.local] address = "127.0.0.1"')
    hosts = {}
    for hname, hraw in hosts_raw.items():
        if not _NAME_RE.match(hname):
            raise ManifestError(file, f"hosts.{hname}", "a host name of letters, digits, '-' or '_'")
        hosts[hname] = _settings(HostSettings, {"name": hname, **(hraw or {})}, file, f"hosts.{hname}")
    return hosts


def _service_tables(raw: dict, file: str) -> tuple[list[dict], dict[str, list[str]], dict[str, str]]:
    """Return the service tables as they will run: names checked, arrays expanded, disabled left out."""
    services_raw = raw.get("services")
    if not isinstance(services_raw, list) or not services_raw:
        raise ManifestError(file, "services", "a non-empty list of [[services]] tables")
    seen: set[str] = set()
    for i, sraw in enumerate(services_raw):
        _check_service_table(sraw, i, seen, file)
    tables, arrays = expand_services(services_raw, file)
    for sraw in tables:
        sraw["_cls"] = import_impl(sraw["impl"], file, f"services.{sraw['name']}.impl")

    def ports(sraw):
        return {p: (spec.optional, spec.default) for p, spec in sraw["_cls"].inputs.items()}

    tables, removed = prune_disabled(tables, ports, file)
    return tables, arrays, removed


def _check_service_table(sraw, i: int, seen: set, file: str) -> None:
    where = f"services[{i}]"
    if not isinstance(sraw, dict):
        raise ManifestError(file, where, "a table")
    extra = sorted(set(sraw) - _SERVICE_KEYS)
    if extra:
        raise ManifestError(file, f"{where}.{extra[0]}", f"one of {sorted(_SERVICE_KEYS)}")
    name = sraw.get("name")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ManifestError(file, f"{where}.name", "a service name of letters, digits, '-' or '_'")
    if name in seen:
        raise ManifestError(file, f"{where}.name", f"a unique service name; {name!r} is used twice")
    if name in ("run", "bus", "shared", "hosts"):
        raise ManifestError(file, f"{where}.name", "a name that is not a section name")
    seen.add(name)
    if "impl" not in sraw:
        raise ManifestError(file, f"services.{name}.impl", 'an implementation "module:Class"')


def _validate_service(sraw: dict, shared: dict, hosts: dict, file: str) -> ServiceSpec:
    """One (expanded) service table -> ServiceSpec; errors name ``services.NAME`` (a member: NAME.i)."""
    name = sraw["name"]
    where = f"services.{name}"
    cls = sraw["_cls"]
    params = _service_params(cls, sraw, shared, file, where)
    inputs = _service_inputs(cls, sraw.get("inputs", {}), file, where)
    process = sraw.get("process", name)
    if not isinstance(process, str) or not _MEMBER_RE.match(process):
        raise ManifestError(file, f"{where}.process", "a process group name")
    host = sraw.get("host", next(iter(hosts)))
    if host not in hosts:
        raise ManifestError(file, f"{where}.host", f"one of the hosts {sorted(hosts)}")
    return ServiceSpec(name, sraw["impl"], cls, params, inputs, process, host)


def _service_params(cls, sraw: dict, shared: dict, file: str, where: str):
    params_raw = sraw.get("params", {})
    if not isinstance(params_raw, dict):
        raise ManifestError(file, f"{where}.params", "a table of parameters")
    field_names = {f.name for f in dataclasses.fields(cls.Params)}
    merged = {k: v for k, v in shared.items() if k in field_names}
    merged.update(expand_param_lists(params_raw, file, f"{where}.params"))
    try:
        return build_params(cls.Params, merged, f"{where}.params")
    except ParamError as exc:
        raise ManifestError(file, exc.key, exc.expected) from None


def _service_inputs(cls, inputs_raw, file: str, where: str) -> dict[str, list[Edge]]:
    if not isinstance(inputs_raw, dict):
        raise ManifestError(file, f"{where}.inputs", "a table mapping input ports to sources")
    for port in inputs_raw:
        if port not in cls.inputs:
            raise ManifestError(
                file, f"{where}.inputs.{port}", f"an input of {cls.__name__}: one of {sorted(cls.inputs) or 'none'}"
            )
    inputs: dict[str, list[Edge]] = {}
    for port, spec in cls.inputs.items():
        src = inputs_raw.get(port, spec.default)
        key = f"{where}.inputs.{port}"
        if src is None or src == [] or src == ():
            if not spec.optional:
                raise ManifestError(file, key, "a source for this required input")
            inputs[port] = []
            continue
        if isinstance(src, (list, tuple)):
            if not spec.many and len(src) != 1:
                raise ManifestError(
                    file, key, f"a single source (this input takes one), got {len(src)}: {', '.join(map(str, src))}"
                )
            inputs[port] = [parse_edge(s, file, f"{key}[{j}]" if spec.many else key) for j, s in enumerate(src)]
        else:
            inputs[port] = [parse_edge(src, file, key)]
    return inputs
