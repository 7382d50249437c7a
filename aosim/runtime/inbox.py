"""Frames from stages in other processes: decoded, checked, held until no local consumer needs them.

Every frame is checked against the plan before a stage sees it: run, producer and port, dtype and
shape, inline or lane as the plan's channel says. A malformed frame is rejected, logged and counted
(the service keeps running); a frame of the wrong iteration (lost, repeated or reordered) stops the
run with a SequenceError, never a silent skip. Zero-copy frames are read-only views of a lane slot,
whose sequence number is checked again when the frame is used and when it is released.
"""

from __future__ import annotations

import dataclasses

from aosim.errors import FrameError, SequenceError
from aosim.stage import InputFrame
from aosim.transport import frames, keys
from aosim.transport.lane import LaneReader, segment_name


@dataclasses.dataclass
class Held:
    """A frame that arrived and waits for its consumers.

    Parameters
    ----------
    frame : aosim.stage.InputFrame
        The frame as a stage receives it.
    lane : tuple or None, default None
        ``(reader, slot, seq)`` when zero-copy (a read-only view of a lane slot), else None.
    """

    frame: InputFrame
    lane: tuple | None = None


class Inbox:
    """The remote inputs of one process.

    Parameters
    ----------
    run_id, process : str
        The run's bus name and this process (in messages).
    plan : aosim.compose.plan.Plan
        Specs and channels of the run.
    sources : iterable of (service, port)
        The remote outputs this process reads.
    cond : threading.Condition
        The runner's condition: held frames are changed under it and waiters notified.
    fail : callable
        ``fail(exc)`` stops the run (a sequence error).
    log : callable
        ``log(text)`` for rejected frames.
    """

    def __init__(self, run_id: str, process: str, plan, sources, cond, fail, log=print):
        self.run_id, self.process, self.plan = run_id, process, plan
        self.cond, self.fail, self.log = cond, fail, log
        self.sources = list(sources)
        self.held: dict[tuple[str, str], dict[int, Held]] = {src: {} for src in self.sources}
        self._next_iter = {src: 0 for src in self.sources}
        self._readers: dict[tuple[str, str], LaneReader] = {}
        self.rejected_frames = 0

    def subscribe(self, bus) -> None:
        """Declare a subscriber per source (and map its lane); call before the start barrier.

        Parameters
        ----------
        bus : aosim.transport.bus.Bus
            The process's bus session.
        """
        for src in self.sources:
            if self.plan.channel_for(src[0], src[1], self.process) == "lane":
                spec = self.plan.specs[src[0]][src[1]]
                self._readers[src] = LaneReader(segment_name(self.run_id, *src), spec.nbytes, self.plan.lane_slots)
                bus.subscribe(lambda data, src=src: self.on_frame(src, data, lane=True), keys.lane(*src))
            else:
                bus.subscribe(lambda data, src=src: self.on_frame(src, data, lane=False), keys.data(*src))

    def _reject(self, why: str) -> None:
        self.rejected_frames += 1
        if self.rejected_frames <= 10 or self.rejected_frames % 1000 == 0:
            self.log(f"[{self.process}] rejected frame #{self.rejected_frames}: {why}")

    def _check(self, src: tuple[str, str], data: bytes, lane: bool):
        """Return (header, array, lane hold) of a valid frame; raise FrameError otherwise."""
        header, arr = frames.decode_frame(data)
        spec = self.plan.specs[src[0]][src[1]]
        if (header.run, header.producer, header.port) != (self.run_id, src[0], src[1]):
            raise FrameError(f"frame of {header.run}/{header.producer}.{header.port} on {src[0]}.{src[1]}")
        if header.dtype != spec.dtype or tuple(header.shape) != tuple(spec.shape):
            raise FrameError(
                f"{src[0]}.{src[1]}: {header.dtype}{list(header.shape)}, expected {spec.dtype}{list(spec.shape)}"
            )
        held_lane = None
        if lane:
            if header.lane is None:
                raise FrameError(f"{src[0]}.{src[1]}: inline frame on the lane key")
            reader = self._readers[src]
            arr = reader.view(header)
            held_lane = (reader, header.lane["slot"], header.lane["seq"])
        elif header.lane is not None:
            raise FrameError(f"{src[0]}.{src[1]}: lane descriptor on the inline key")
        return header, arr, held_lane

    def on_frame(self, src: tuple[str, str], data: bytes, lane: bool) -> None:
        """Check a sample of ``src`` (in Zenoh's thread), then hold it or reject it.

        A malformed frame is rejected, logged and counted; one of the wrong iteration stops the
        run with a SequenceError (through ``fail``).

        Parameters
        ----------
        src : tuple of (str, str)
            The source's ``(service, port)``.
        data : bytes
            The encoded frame (``aosim.transport.frames``).
        lane : bool
            True when it came on the lane key (a zero-copy descriptor).
        """
        try:
            header, arr, held_lane = self._check(src, data, lane)
        except FrameError as exc:
            self._reject(str(exc))
            return
        except Exception as exc:  # a frame must never take the service down
            self._reject(f"{type(exc).__name__}: {exc}")
            return
        spec = self.plan.specs[src[0]][src[1]]
        frame = InputFrame(
            array=arr,
            iteration=header.iteration,
            time_s=header.time_s,
            units=header.units,
            meta={**spec.meta, **header.meta},
            producer=src[0],
            port=src[1],
        )
        with self.cond:
            expected = self._next_iter[src]
            if header.iteration != expected:
                self.fail(
                    SequenceError(
                        f"{self.process}: frame {header.iteration} of {src[0]}.{src[1]} arrived, "
                        f"expected {expected}: a frame was lost, repeated or reordered"
                    )
                )
                return
            self._next_iter[src] = expected + 1
            self.held[src][header.iteration] = Held(frame, held_lane)
            self.cond.notify_all()

    def take(self, src: tuple[str, str], j: int) -> InputFrame:
        """Return the held frame of ``src`` at iteration ``j`` (it must be there), its lane slot checked.

        Parameters
        ----------
        src : tuple of (str, str)
            The source's ``(service, port)``.
        j : int
            The frame's iteration.

        Returns
        -------
        aosim.stage.InputFrame
            The frame (for a lane, a read-only view of its slot).
        """
        h = self.held[src][j]
        if h.lane is not None:
            reader, slot, seq = h.lane
            reader.check(slot, seq)
        return h.frame

    def release(self, src: tuple[str, str], through: int) -> None:
        """Drop the frames of ``src`` up to iteration ``through``, checking their lane slots.

        Parameters
        ----------
        src : tuple of (str, str)
            The source's ``(service, port)``.
        through : int
            The last iteration to drop (inclusive).
        """
        held = self.held[src]
        with self.cond:
            for j in [j for j in held if j <= through]:
                h = held.pop(j)
                if h.lane is not None:
                    reader, slot, seq = h.lane
                    reader.check(slot, seq)

    def close(self) -> None:
        """Unmap the lanes and drop every held frame."""
        for reader in self._readers.values():
            reader.close()
        for held in self.held.values():
            held.clear()
