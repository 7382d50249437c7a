"""What a viewer receives: copied out of the bus in Zenoh's thread, classified, decimated, queued.

The subscriber callback only copies bytes (and reads one header per key, once, to classify it):
decoding and logging happen in the main thread (``drawing.py``), so a slow viewer never holds the
bus. Series frames (Strehl, slopes, small vectors) are queued, never dropped (bounded: overflow is
counted); of images only the latest waits, at most ``image_hz`` per key per second (decimation).
"""

from __future__ import annotations

import collections
import threading
import time

import numpy as np

from aosim.transport import frames
from aosim.transport.views import SMALL_BYTES  # outputs up to this size come every iteration, batched
from aosim.viewer.decimation import RateGate

DISCOVERY_S = 1.0  # keys seen within this long of the last new one are the run's outputs
MAX_SERIES_QUEUE = 200_000  # series frames waiting to be decoded (~2 KiB each at most)
SERIES_KINDS = {"strehl", "slopes"}


class Stats:
    """What a viewer received, logged, skipped and failed to log (reported when it stops)."""

    def __init__(self):
        self.received = 0
        self.malformed = 0
        self.logged: collections.Counter = collections.Counter()  # entity -> frames/values logged
        self.decimated: collections.Counter = collections.Counter()  # key -> skipped by image_hz
        self.dropped: collections.Counter = collections.Counter()  # key -> replaced while waiting
        self.series_overflow = 0
        self.errors: collections.Counter = collections.Counter()  # logging errors by type
        self.first_error: str | None = None

    def report(self) -> str:
        """Return the counts in words (reported when the viewer stops).

        Returns
        -------
        str
            Several lines: frames received, malformed, dropped, decimated, series overflow, logging
            errors and the count logged per entity.
        """
        lines = [
            f"frames received {self.received}, malformed {self.malformed}, images dropped (behind) "
            f"{sum(self.dropped.values())}, decimated (image_hz) {sum(self.decimated.values())}, "
            f"series overflow {self.series_overflow}"
        ]
        if self.errors:
            lines.append(f"logging errors {dict(self.errors)} (first: {self.first_error})")
        for ent in sorted(self.logged):
            lines.append(f"  {ent}: {self.logged[ent]}")
        if self.dropped:
            lines.append("  dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())))
        return "\n".join(lines)


class Intake:
    """Take the view frames in Zenoh's thread: copy bytes out, decimate images, decode a header once per key.

    Called as ``intake(key, payload)`` (``payload.to_bytes()`` copies it out).

    Parameters
    ----------
    prefix : str
        Stripped from each key to name its output ("view/": keys are then "<svc>/<port>").
    image_hz : float
        At most this many images per key per second.
    stats : Stats
        The viewer's counts.
    """

    def __init__(self, prefix: str, image_hz: float, stats: Stats):
        self.prefix = prefix
        self.gate = RateGate(image_hz)
        self.stats = stats
        self.lock = threading.Lock()
        self.series: collections.deque = collections.deque()
        self.slots: dict[str, bytes] = {}
        self.classes: dict[str, str] = {}  # key -> "series" | "small" | "image"
        self.discovered_t: float | None = None  # when the last new key was seen

    def _classify(self, data: bytes) -> str:
        header, _ = frames.decode_header(data)
        kind = header.meta.get("kind")
        n = 1
        for d in header.shape:
            n *= d
        rows = header.meta.get("batch_iterations")
        if isinstance(rows, list) and rows and header.shape and header.shape[0] == len(rows):
            n //= len(rows)  # a batch of per-iteration rows: the class is that of one row, whatever the batch's length
        if kind in SERIES_KINDS or n <= 16:
            return "series"
        return "small" if n * np.dtype(header.dtype).itemsize <= SMALL_BYTES else "image"

    def __call__(self, key: str, payload) -> None:
        try:
            rel = str(key).removeprefix(self.prefix)
            cls = self.classes.get(rel)
            if cls is None:
                data = payload.to_bytes()
                try:
                    cls = self._classify(data)
                except frames.FrameError:
                    with self.lock:
                        self.stats.received += 1
                        self.stats.malformed += 1
                    return
                self.classes[rel] = cls
                self.discovered_t = time.monotonic()
            else:
                data = None
            now = time.monotonic()
            with self.lock:
                self.stats.received += 1
                if cls == "series":
                    if len(self.series) >= MAX_SERIES_QUEUE:
                        self.stats.series_overflow += 1
                        return
                    self.series.append((rel, data if data is not None else payload.to_bytes()))
                    return
                if not self.gate.due(rel, now):
                    self.stats.decimated[rel] += 1
                    return
                if rel in self.slots:
                    self.stats.dropped[rel] += 1
                self.slots[rel] = data if data is not None else payload.to_bytes()
        except Exception:  # never raise into Zenoh
            with self.lock:
                self.stats.malformed += 1

    def take(self) -> tuple[list, dict]:
        """Take what waits to be decoded and logged (main thread).

        Returns
        -------
        series : list of tuple of (str, bytes)
            ``(output, frame bytes)`` of every series frame queued, in arrival order.
        slots : dict of str to bytes
            The latest image frame waiting per output.
        """
        with self.lock:
            series = list(self.series)
            self.series.clear()
            slots, self.slots = self.slots, {}
        return series, slots
