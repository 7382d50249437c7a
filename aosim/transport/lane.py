"""Zero-copy lane for large frames between processes on one host.

Zenoh's Python payloads have no buffer protocol, so every array received through Zenoh costs a copy
(~6 ms at 16 MiB). For large frames the producer instead writes the payload once into a ring of slots
in a shared-memory segment that the runtime owns (/dev/shm), and Zenoh carries only a small
descriptor frame (segment, slot, sequence). The reader maps the segment once and hands the stage a
read-only numpy view: no copy on the receiving side.

Each slot starts with a 64-byte header whose first word is a sequence number used as a seqlock:
odd while the producer writes, ``2·(n+1)`` once frame n is complete. A reader checks the sequence
when it takes the view and again when it releases it; a slot that was reused in between (a slow or
late reader) raises StaleSlotError instead of being misread. Lockstep credits (see scheduler) keep
producers from lapping their readers, so in a correct run this never fires.
"""

from __future__ import annotations

import mmap
import os
import re

import numpy as np

from aosim.errors import FrameError, StaleSlotError

SHM_DIR = "/dev/shm"
_SLOT_HEADER = 64
_PAGE = 4096


def segment_name(run_id: str, service: str, port: str) -> str:
    """Return the name of the segment of one output port.

    Parameters
    ----------
    run_id : str
        The run's bus name.
    service : str
        The publishing service.
    port : str
        Its output port.

    Returns
    -------
    str
        ``aosim-<run_id>-<service>-<port>``, every character outside [A-Za-z0-9._-] made ``_``.
    """
    return re.sub(r"[^A-Za-z0-9._-]", "_", f"aosim-{run_id}-{service}-{port}")


def slot_bytes(nbytes: int) -> int:
    """Return the size of one slot: its 64-byte header and the payload, rounded up to 4096-byte pages.

    Parameters
    ----------
    nbytes : int
        Payload bytes per frame.

    Returns
    -------
    int
        Bytes per slot (the slots' stride in the segment), a multiple of 4096.
    """
    return -(-(_SLOT_HEADER + nbytes) // _PAGE) * _PAGE


class LaneWriter:
    """Producer side: ``slots`` slots of ``nbytes`` payload each, in /dev/shm/<name>.

    The segment is created (mode 0600, truncated) on construction.

    Parameters
    ----------
    name : str
        The segment's name (:func:`segment_name`).
    nbytes : int
        Payload bytes per frame.
    slots : int
        Slots in the ring.
    """

    def __init__(self, name: str, nbytes: int, slots: int):
        self.name, self.nbytes, self.slots = name, int(nbytes), int(slots)
        self.stride = slot_bytes(self.nbytes)
        self.path = os.path.join(SHM_DIR, name)
        fd = os.open(self.path, os.O_CREAT | os.O_RDWR | os.O_TRUNC, 0o600)
        try:
            os.ftruncate(fd, self.stride * self.slots)
            self._map = mmap.mmap(fd, self.stride * self.slots)
        finally:
            os.close(fd)
        # the slots' sequence words; None once closed (the view must go before the mapping can close)
        self._seq: np.ndarray | None = np.ndarray(
            (self.slots,), dtype=np.uint64, buffer=self._map, offset=0, strides=(self.stride,)
        )
        self._count = 0

    def write(self, array: np.ndarray) -> tuple[int, int, int]:
        """Copy ``array`` into the next slot.

        Parameters
        ----------
        array : ndarray
            C-contiguous, exactly ``nbytes`` bytes (any dtype and shape).

        Returns
        -------
        slot : int
            The slot written.
        seq : int
            Its sequence number, ``2·(n+1)`` for the n-th frame written.
        offset : int
            The payload's byte offset in the segment.

        Raises
        ------
        FrameError
            If ``array`` is not ``nbytes`` bytes.
        """
        if array.nbytes != self.nbytes:
            raise FrameError(f"lane {self.name}: array of {array.nbytes} bytes, slots hold {self.nbytes}")
        seqs = self._seq
        assert seqs is not None, f"lane {self.name}: written after it was closed"
        slot = self._count % self.slots
        seq = 2 * (self._count + 1)
        offset = slot * self.stride + _SLOT_HEADER
        seqs[slot] = seq - 1  # odd: being written
        dst = np.ndarray(array.shape, dtype=array.dtype, buffer=self._map, offset=offset)
        np.copyto(dst, array, casting="no")
        seqs[slot] = seq
        self._count += 1
        return slot, seq, offset

    def close(self, unlink: bool = True) -> None:
        """Unmap the segment (left to the process while a view is alive) and unlink it.

        Parameters
        ----------
        unlink : bool, optional
            Remove the segment from /dev/shm; default True.
        """
        self._seq = None
        try:
            self._map.close()
        except BufferError:
            pass  # a view is still alive; the mapping goes with the process
        if unlink:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass


class LaneReader:
    """Consumer side of one segment: read-only views with seqlock checks.

    The segment is mapped on the first view.

    Parameters
    ----------
    name : str
        The segment's name (:func:`segment_name`).
    nbytes : int
        Payload bytes per frame.
    slots : int
        Slots in the ring.
    """

    def __init__(self, name: str, nbytes: int, slots: int):
        self.name, self.nbytes, self.slots = name, int(nbytes), int(slots)
        self.stride = slot_bytes(self.nbytes)
        self._map: mmap.mmap | None = None  # mapped on the first view

    def _open(self):
        fd = os.open(os.path.join(SHM_DIR, self.name), os.O_RDONLY)
        try:
            size = os.fstat(fd).st_size
            if size != self.stride * self.slots:
                raise FrameError(f"lane {self.name}: segment is {size} bytes, expected {self.stride * self.slots}")
            self._map = mmap.mmap(fd, size, prot=mmap.PROT_READ)
        finally:
            os.close(fd)
        self._seq: np.ndarray | None = np.ndarray(
            (self.slots,), dtype=np.uint64, buffer=self._map, offset=0, strides=(self.stride,)
        )

    def view(self, header) -> np.ndarray:
        """Return a read-only array for a descriptor header (validated against this lane).

        Parameters
        ----------
        header : FrameHeader
            A lane frame's header (``header.lane`` set).

        Returns
        -------
        ndarray
            A read-only view into the segment, ``header.dtype`` and ``header.shape``; valid until
            the producer reuses the slot (:meth:`check` tells).

        Raises
        ------
        FrameError
            If the descriptor names another segment, a slot or offset outside the lane, another
            size, or an odd sequence; or the segment has the wrong size.
        StaleSlotError
            If the slot no longer holds that frame.
        """
        lane = header.lane
        if lane["segment"] != self.name:
            raise FrameError(f"descriptor names segment {lane['segment']!r}, expected {self.name!r}")
        slot, seq, offset = lane["slot"], lane["seq"], lane["offset"]
        if not (0 <= slot < self.slots) or offset != slot * self.stride + _SLOT_HEADER:
            raise FrameError(f"descriptor slot {slot} / offset {offset} outside lane {self.name}")
        if header.nbytes != self.nbytes or lane["nbytes"] != self.nbytes:
            raise FrameError(f"descriptor of {header.nbytes} bytes, lane {self.name} carries {self.nbytes}")
        if seq % 2:
            raise FrameError(f"descriptor sequence {seq} is odd (a slot being written)")
        if self._map is None:
            self._open()
        self.check(slot, seq)
        arr = np.ndarray(header.shape, dtype=header.dtype, buffer=self._map, offset=offset)
        return arr

    def check(self, slot: int, seq: int) -> None:
        """Raise StaleSlotError if ``slot`` no longer holds frame ``seq``.

        Parameters
        ----------
        slot : int
            The slot of the view.
        seq : int
            The sequence number its descriptor gave.

        Raises
        ------
        StaleSlotError
            If the producer reused the slot since.
        """
        assert self._seq is not None, f"lane {self.name}: checked after it was closed"
        now = int(self._seq[slot])
        if now != seq:
            raise StaleSlotError(
                f"lane {self.name} slot {slot}: holds sequence {now}, reader expected {seq} "
                "(the producer reused the slot before this reader released it)"
            )

    def close(self) -> None:
        """Unmap the segment (left to the process while a view is alive)."""
        if self._map is not None:
            self._seq = None
            try:
                self._map.close()
            except BufferError:
                pass
            self._map = None


def remove_segments(names) -> int:
    """Unlink the named segments if they exist (after a crash).

    Parameters
    ----------
    names : iterable of str
        Segment names in /dev/shm.

    Returns
    -------
    int
        How many were removed.
    """
    removed = 0
    for n in names:
        try:
            os.unlink(os.path.join(SHM_DIR, n))
            removed += 1
        except OSError:
            pass
    return removed
