"""What leaves one process on the bus: output frames, progress reports, iteration stamps.

An output with a consumer in another process goes out as the plan's channel says: on
``data/<svc>/<port>`` inline (through Zenoh SHM when every consumer is on this host), and/or written
once into a slot of its zero-copy lane with a descriptor on ``lane/<svc>/<port>``. After each step a
service reports ``progress/<svc>`` (credits of the producers it reads); each process batches the
finish times of its iterations on ``stamps/<process>`` for the launchers (``stamps.py``).
"""

from __future__ import annotations

import numpy as np

from aosim.runtime.stamps import StampBatch
from aosim.transport import frames, keys
from aosim.transport.lane import LaneWriter, segment_name


class Outbox:
    """Publish the outputs, progress reports and stamps of the services of one process.

    Parameters
    ----------
    bus : aosim.transport.bus.Bus
        The process's bus.
    run_id, process : str
        The run's bus name and this process.
    plan : aosim.compose.plan.Plan
        Specs, consumers and channels.
    outputs : mapping
        local service -> its output port names.
    remote : callable
        ``remote((service, port))``: whether a consumer of that output runs in another process (the
        plan's channels follow the manifest's process groups; a single-process run has none remote).
    progress : bool
        Whether to send progress reports and stamps (False when every stage runs in this process:
        nobody needs credits and no launcher follows).
    """

    def __init__(self, bus, run_id: str, process: str, plan, outputs, remote, progress: bool = True):
        self.bus, self.run_id = bus, run_id
        self._pubs: dict = {}
        self._lanes: dict[tuple[str, str], LaneWriter] = {}
        self._use_shm: dict[tuple[str, str], bool] = {}
        for name, ports in outputs.items():
            for port in ports:
                chans = plan.channels.get((name, port))
                if not chans or not remote((name, port)):
                    continue  # every consumer runs in this process: nothing goes on the bus
                self._use_shm[(name, port)] = "shm" in chans  # decided once: the placement is fixed
                if "shm" in chans or "tcp" in chans:
                    self._pubs[(name, port, "data")] = bus.publisher(keys.data(name, port))
                if "lane" in chans:
                    self._pubs[(name, port, "lane")] = bus.publisher(keys.lane(name, port))
                    self._lanes[(name, port)] = LaneWriter(
                        segment_name(run_id, name, port), plan.specs[name][port].nbytes, plan.lane_slots
                    )
        self.sends = frozenset({(n, p) for n, p, _ in self._pubs})
        self.progress = progress
        self._progress_pubs = {n: bus.publisher(keys.progress(n)) for n in outputs}
        self.stamps: StampBatch | None = None
        if progress:
            stamp_pub = bus.publisher(keys.stamps(process))
            self.stamps = StampBatch(process, lambda msg: bus.publish_msg(stamp_pub, msg))

    def publish(self, name: str, port: str, k: int, t: float, arr: np.ndarray, meta: dict, units: str) -> None:
        """Publish output ``port`` of ``name`` at iteration ``k``, if anyone remote reads it.

        Parameters
        ----------
        name : str
            The producing service.
        port : str
            The output port.
        k : int
            The iteration.
        t : float
            Simulated time of the iteration, in seconds.
        arr : ndarray
            The output, of the port's declared shape and dtype (C-contiguous).
        meta : dict
            Per-frame metadata on top of the port's static meta.
        units : str
            The port's units (``PortSpec.units``).
        """
        lane = self._lanes.get((name, port))
        if lane is not None:
            slot, seq, offset = lane.write(arr)
            header = frames.make_header(
                self.run_id,
                name,
                port,
                k,
                t,
                arr,
                units=units,
                meta=meta,
                lane={"segment": lane.name, "slot": slot, "seq": seq, "offset": offset, "nbytes": arr.nbytes},
            )
            self.bus.put(self._pubs[(name, port, "lane")], frames.encode_frame(header, None), use_shm=False)
        pub = self._pubs.get((name, port, "data"))
        if pub is not None:
            header = frames.make_header(self.run_id, name, port, k, t, arr, units=units, meta=meta)
            self.bus.put(pub, frames.encode_frame(header, arr), use_shm=self._use_shm[(name, port)])

    def report(self, name: str, k: int) -> None:
        """Report that ``name`` finished iteration ``k`` (credits of its producers in other processes).

        Parameters
        ----------
        name : str
            The local service.
        k : int
            The iteration it finished.
        """
        if self.progress:
            self.bus.publish_msg(self._progress_pubs[name], {"service": name, "k": k})

    def finished_iteration(self) -> None:
        """Note that every local service finished the next iteration (a stamp)."""
        if self.stamps is not None:
            self.stamps.finished()

    def close(self) -> None:
        """Close the zero-copy lanes this process writes."""
        for lane in self._lanes.values():
            lane.close()
