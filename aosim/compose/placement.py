"""Where each port's frames travel: in-process, Zenoh (SHM or TCP) or the zero-copy lane.

The rule is computed identically by every process from the manifest alone, so producers and
consumers agree on the channel without negotiating.
"""

from __future__ import annotations

from aosim.compose.graph import consumers


def channels(manifest, service: str, port: str) -> dict[str, set[str]]:
    """{"lane"|"shm"|"tcp": consumer processes} for remote consumers of (service, port)."""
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
    for mode, procs in channels(manifest, service, port).items():
        if consumer_process in procs:
            return mode
    raise KeyError((service, port, consumer_process))


def max_delay(manifest) -> int:
    return max([e.delay for s in manifest.services for edges in s.inputs.values() for e in edges] or [0])


def lane_slots(manifest) -> int:
    """Slots per lane: enough that a producer held to ``window`` never laps a delayed reader."""
    return max(manifest.bus.lane_slots, manifest.bus.window + max_delay(manifest) + 2)
