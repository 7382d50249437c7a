"""Who joins the bus and where: participants (launchers and worker processes) and endpoints.

Every participant listens on its own endpoint and connects to the participants listed before it,
so the peers form a full mesh with one link per pair and no router.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from aosim.errors import ManifestError
from aosim.transport.bus import free_ports
from aosim.transport import keys
from aosim.transport.trust import Owned, Tls


@dataclasses.dataclass(frozen=True)
class Participant:
    """One participant of a run's bus and the endpoint it listens on.

    Parameters
    ----------
    name : str
        ``"launcher-<host>"`` or a process group name.
    host : str
        The manifest host it runs on.
    endpoint : str
        ``tcp/<address>:<port>`` (``tls/...`` when ``[bus] tls`` is on).
    """

    name: str  # "launcher-<host>" or a process group name
    host: str
    endpoint: str  # tcp/<address>:<port>


def used_hosts(manifest) -> list[str]:
    """Return the hosts that run at least one service.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.

    Returns
    -------
    list of str
        Host names, in manifest order.
    """
    used = {s.host for s in manifest.services}
    return [h for h in manifest.hosts if h in used]


def plan(manifest, ports: list[int] | None = None) -> list[Participant]:
    """Return the participants in connection order: launchers first, then worker processes.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    ports : list of int or None, optional
        A port per participant; None (default): ``bus.port_base + i``, or free ports on
        ``bus.listen_address`` when ``port_base`` is 0.

    Returns
    -------
    list of Participant
        One per used host's launcher and per process group; each connects to those before it.
    """
    names = participant_hosts(manifest)
    if ports is None:
        if manifest.bus.port_base:
            ports = [manifest.bus.port_base + i for i in range(len(names))]
        else:
            ports = free_ports(len(names), manifest.bus.listen_address)
    out = []
    scheme = "tls" if manifest.bus.tls or manifest.bus.isolate_participants else "tcp"
    for (name, host), port in zip(names, ports):
        out.append(Participant(name, host, f"{scheme}/{listen_address(manifest, host)}:{port}"))
    return out


def participant_hosts(manifest) -> list[tuple[str, str]]:
    """Return every participant's name and host, in connection order (no ports drawn).

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.

    Returns
    -------
    list of (str, str)
        ``(name, host)``: each used host's launcher, then each process group.
    """
    names = [(f"launcher-{h}", h) for h in used_hosts(manifest)]
    return names + [(p, manifest.process_host(p)) for p in manifest.processes]


def listen_address(manifest, host: str) -> str:
    """Return the address the participants of ``host`` listen on.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    host : str
        A used host.

    Returns
    -------
    str
        The host's ``address`` when services span hosts, else ``bus.listen_address``.
    """
    return manifest.hosts[host].address if len(used_hosts(manifest)) > 1 else manifest.bus.listen_address


def host_tls(manifest, host: str) -> Tls | None:
    """Return the certificate files of ``host`` when ``[bus] tls`` is on.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    host : str
        The manifest host whose files are wanted.

    Returns
    -------
    Tls or None
        Absolute paths ("{host}" replaced, relative paths taken from the manifest's folder); None
        when TLS is off.
    """
    b = manifest.bus
    if not b.tls:
        return None
    base = Path(manifest.path).resolve().parent

    def resolve(value: str) -> str:
        p = Path(value.replace("{host}", host))
        return str(p if p.is_absolute() else base / p)

    return Tls(resolve(b.tls_ca), resolve(b.tls_certificate), resolve(b.tls_private_key))


def this_host(manifest, host: str | None) -> str:
    """Return the host this ``aosim up`` runs for.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    host : str or None
        ``--host``; None: the only used host.

    Returns
    -------
    str
        The host's name.

    Raises
    ------
    ManifestError
        If ``host`` is None while services span several hosts, or names no used host.
    """
    hosts = used_hosts(manifest)
    if host is None:
        if len(hosts) > 1:
            raise ManifestError(
                str(manifest.path),
                "hosts",
                f"one host per `aosim up`: services span {hosts}; say which this is with --host",
            )
        return hosts[0]
    if host not in hosts:
        raise ManifestError(str(manifest.path), "hosts", f"--host to be one of {hosts}, got {host!r}")
    return host


def connects(participants: list[Participant], me: str) -> list[str]:
    """Return the endpoints participant ``me`` connects to: those of the participants before it.

    Parameters
    ----------
    participants : list of Participant
        The run's participants, in connection order (:func:`plan`).
    me : str
        This participant's name.

    Returns
    -------
    list of str
        Endpoints, in participant order.
    """
    idx = [p.name for p in participants].index(me)
    return [p.endpoint for p in participants[:idx]]


def endpoint_of(participants: list[Participant], me: str) -> str:
    """Return the endpoint participant ``me`` listens on.

    Parameters
    ----------
    participants : list of Participant
        The run's participants.
    me : str
        A participant's name.

    Returns
    -------
    str
        Its endpoint.
    """
    return next(p.endpoint for p in participants if p.name == me)


def ownership(manifest, participants: list[Participant]) -> dict[str, Owned]:
    """Map each participant to the run's keys that it alone writes (``bus.isolate_participants``).

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest: which process hosts which services.
    participants : list of Participant
        The run's participants (:func:`plan`): launchers and worker processes.

    Returns
    -------
    dict of str to aosim.transport.trust.Owned
        Participant name -> its keys, relative to the run: a process its services' ``data``, ``lane``,
        ``view`` and ``progress`` keys and their ``ctl`` queryables; every participant its own
        ``stamps``, ``setup``, ``event`` and ``ctlstate`` keys, its ``ctl/_run`` queryable, its
        ``alive`` and ``ready`` tokens; launchers also ``status``, ``stop`` (a worker stops itself,
        and a client's stop is a query) and ``ctl/_status``.
    """
    services = manifest.processes
    out = {}
    for p in participants:
        n = p.name
        puts = [keys.stamps(n), keys.setup(n), keys.event(n), keys.ctlstate(n)]
        queryables = [keys.ctl_run(n)]
        for svc in services.get(n, []):
            puts += [keys.data(svc, keys.ANY), keys.lane(svc, keys.ANY), keys.view(svc, keys.ANY), keys.progress(svc)]
            queryables.append(keys.ctl(svc))
        if n not in services:  # a launcher (it hosts no services)
            puts += [keys.status(), keys.stop()]  # only a launcher stops the run over the bus
            queryables.append(keys.ctl_status())
        out[n] = Owned(puts, [keys.alive(n), keys.ready(n, keys.ANY)], queryables)
    return out
