"""Where each port's frames travel: in-process, Zenoh (SHM or TCP) or the zero-copy lane.

The rule is computed identically by every process from the manifest alone, so producers and
consumers agree on the channel without negotiating.
"""

from __future__ import annotations

from aosim.compose.graph import consumers


def channels(manifest, service: str, port: str) -> dict[str, set[str]]:
    """Return the channels that carry (service, port) to consumers in other processes.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest (``specs`` set).
    service : str
        The publishing service.
    port : str
        Its output port.

    Returns
    -------
    dict of str to set of str
        ``{"lane" | "shm" | "tcp": consumer processes}``; empty when no other process consumes it.
    """
    src = manifest.service(service)
    spec = manifest.specs[service][port]
    bus = manifest.bus
    out: dict[str, set[str]] = {}
    for consumer, _inp, _delay in consumers(manifest).get((service, port), []):
        c = manifest.service(consumer)
        if c.process == src.process:
            continue
        if c.host != src.host:
            mode = "tcp"
        elif bus.lane and spec.nbytes >= bus.lane_threshold_bytes:
            mode = "lane"
        else:
            mode = "shm" if bus.shm else "tcp"
        out.setdefault(mode, set()).add(c.process)
    # one inline publication serves both SHM and TCP consumers; SHM only if every one is local
    if "tcp" in out and "shm" in out:
        out["tcp"] |= out.pop("shm")
    return out


def channel_for(manifest, service: str, port: str, consumer_process: str) -> str:
    """Return how (service, port) reaches ``consumer_process``.

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    service : str
        The publishing service.
    port : str
        Its output port.
    consumer_process : str
        A consumer's process group.

    Returns
    -------
    str
        "lane", "shm" or "tcp".

    Raises
    ------
    KeyError
        If ``consumer_process`` does not consume (service, port) from another process.
    """
    for mode, procs in channels(manifest, service, port).items():
        if consumer_process in procs:
            return mode
    raise KeyError((service, port, consumer_process))


def max_delay(manifest) -> int:
    """Return the largest delay of any wire of the manifest.

    Parameters
    ----------
    manifest : Manifest
        The manifest.

    Returns
    -------
    int
        The largest delay, in iterations (0 without delayed wires).
    """
    return max([e.delay for s in manifest.services for edges in s.inputs.values() for e in edges] or [0])


def lane_slots(manifest) -> int:
    """Return the slots per lane: enough that a producer held to ``window`` never laps a delayed reader.

    Parameters
    ----------
    manifest : Manifest
        The manifest.

    Returns
    -------
    int
        ``max(bus.lane_slots, bus.window + max_delay + 2)``.
    """
    return max(manifest.bus.lane_slots, manifest.bus.window + max_delay(manifest) + 2)
