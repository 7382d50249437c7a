"""Outputs for live viewers: what a process publishes on ``view/<svc>/<port>`` while someone listens.

Small outputs (≤ SMALL_BYTES: Strehl, slopes, commands) are kept for every iteration and sent in
batches every ``interval_s``, one frame of shape (n, *shape) with meta ``batch_iterations`` and
``batch_time_s``; large ones (screens, spots, DM surfaces, PSFs) as one frame per ``interval_s``. Both
go out at the first iteration in each period of a grid of the host's monotonic clock (multiples of
``interval_s``), which every process on the host shares: a viewer receives one burst per period, not
frames scattered over it, and a viewer costs a few messages per second, not one per iteration per output.

The loop's thread only copies: a batch row per iteration, a large frame when one is due. Building
the frames and handing them to Zenoh happens on a sender thread, behind a bounded queue that drops
(and counts) rather than blocks, so a slow or absent viewer never holds up an iteration. Whether an
output has subscribers is asked of Zenoh once every MATCH_REFRESH_S for all outputs, not per output
per iteration; an output nobody follows costs one dict lookup.
"""

from __future__ import annotations

import queue
import threading

import numpy as np

from aosim.transport import frames, keys

SMALL_BYTES = 4096  # outputs up to this size are batched (every iteration), larger ones decimated
MATCH_REFRESH_S = 0.5  # how often the subscribers of every view key are looked up
MAX_PENDING = 64  # frames waiting for the sender thread before new ones are dropped
STATIC_LIST_MAX = 64  # longer lists in a port's static metadata (a WFS valid mask) stay off views


def _name_os_thread(name: str) -> None:
    """Name the calling thread for top, /proc and py-spy (Linux; elsewhere nothing happens)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except Exception:
        pass


class ViewBatch:
    """Small outputs of one port waiting for the next view batch.

    Rows of a preallocated array that doubles when full (one row copy per iteration, no
    allocation), with their iterations and times.

    Parameters
    ----------
    shape : tuple of int
        Shape of one iteration's output.
    dtype : dtype-like
        Its dtype.
    capacity : int, optional
        Rows allocated at first; default 64.
    """

    def __init__(self, shape: tuple[int, ...], dtype, capacity: int = 64):
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self.rows = np.empty((capacity, *self.shape), dtype=self.dtype)
        self.n = 0
        self.iterations: list[int] = []
        self.times: list[float] = []

    def add(self, arr: np.ndarray, k: int, t: float) -> None:
        """Append one iteration's output.

        Parameters
        ----------
        arr : ndarray
            The output, shape ``shape`` (copied into the next row).
        k : int
            Its iteration.
        t : float
            Its simulated time, seconds.
        """
        if self.n == len(self.rows):
            grown = np.empty((2 * len(self.rows), *self.shape), dtype=self.dtype)
            grown[: self.n] = self.rows
            self.rows = grown
        self.rows[self.n] = arr
        self.n += 1
        self.iterations.append(k)
        self.times.append(t)

    def take(self) -> tuple[np.ndarray, list[int], list[float]]:
        """Take the batch's rows, iterations and times (the caller owns them), and empty the batch.

        Returns
        -------
        rows : ndarray, shape (n, *shape)
            The n outputs since the last take.
        iterations : list of int
            Their iterations, length n.
        times : list of float
            Their simulated times in seconds, length n.
        """
        out = (self.rows[: self.n], self.iterations, self.times)
        self.rows = np.empty_like(self.rows)  # the taken rows go to the sender thread untouched
        self.n, self.iterations, self.times = 0, [], []
        return out


def _static_meta(meta: dict) -> dict:
    """Return the part of a port's declared metadata that goes on every view frame (short values only)."""
    return {
        k: v
        for k, v in meta.items()
        if isinstance(v, (str, int, float, bool))
        or (isinstance(v, list) and len(v) <= STATIC_LIST_MAX and all(isinstance(x, (str, int, float)) for x in v))
    }


class ViewPublisher:
    """View frames of one process's outputs.

    ``offer`` and ``refresh`` run on the loop's thread; ``close`` sends the last partial batches and
    stops the sender thread.

    Parameters
    ----------
    bus : Bus
        The process's bus.
    run_id : str
        The run's bus name.
    specs : dict of tuple of (str, str) to PortSpec
        ``{(service, port): PortSpec}`` of the outputs to offer.
    interval_s : float
        The batch and decimation period in seconds (``bus.view_interval_s``).
    log : callable, optional
        ``log(text)`` for the first few frames that could not be sent; default print.
    """

    def __init__(self, bus, run_id: str, specs: dict, interval_s: float, log=print):
        self.run_id = run_id
        self.interval_s = float(interval_s)
        self.log = log
        self._pubs = {key: bus.best_effort_publisher(keys.view(*key)) for key in specs}
        self._small = {key: spec for key, spec in specs.items() if spec.nbytes <= SMALL_BYTES}  # batched
        self._frame_meta = {key: (spec.units, _static_meta(spec.meta)) for key, spec in specs.items()}
        self._active: dict = {}  # key -> True while someone subscribes
        self._checked = -1e18
        self._last: dict = {}
        self._batches: dict = {}
        self._queue: queue.Queue = queue.Queue(MAX_PENDING)
        self._sender: threading.Thread | None = None
        self._closed = False
        self.dropped = 0  # frames refused by a full queue
        self.failed = 0  # frames that could not be built or sent
        self.sent = 0  # frames handed to Zenoh (which may still drop one under congestion)

    # ------------------------------------------------------------ loop thread
    def refresh(self, now: float) -> None:
        """Look up which view keys have subscribers, at most every MATCH_REFRESH_S.

        Parameters
        ----------
        now : float
            The monotonic clock, seconds.
        """
        if now - self._checked < MATCH_REFRESH_S:
            return
        self._checked = now
        for key, pub in self._pubs.items():
            try:
                matched = bool(pub.matching_status.matching)
            except Exception:  # the status is an optimisation: when in doubt, publish
                matched = True
            if matched:
                self._active[key] = True
            elif self._active.pop(key, None):
                self._batches.pop(key, None)

    def offer(self, key: tuple[str, str], k: int, t: float, arr: np.ndarray, meta: dict, now: float) -> None:
        """Offer one output of iteration ``k``: kept for the next batch, or copied and sent when due.

        A large output is copied and sent when a frame is due; nothing happens while no one
        subscribes to it.

        Parameters
        ----------
        key : tuple of (str, str)
            ``(service, port)`` of the output.
        k : int
            The iteration.
        t : float
            Its simulated time, seconds.
        arr : ndarray
            The output, its spec's shape and dtype; its stage may reuse it after this returns.
        meta : dict
            The frame's own metadata (copied; the stage may reuse it).
        now : float
            The monotonic clock, seconds.
        """
        if key not in self._active:
            return
        # due on the first offer in each period of a grid every process shares (the host's monotonic
        # clock): the frames of all outputs and processes go out together, so a viewer's host wakes a
        # few times a second for a burst rather than at scattered moments (each wake-up of an idle
        # vCPU costs the run more than the frame itself, see bench/RESULTS.md §4)
        tick = now // self.interval_s if self.interval_s > 0 else now
        due = self._last.get(key) != tick
        if key in self._small:
            batch = self._batches.get(key)
            if batch is None:
                spec = self._small[key]
                self._batches[key] = batch = ViewBatch(spec.shape, spec.dtype)
            batch.add(arr, k, t)
            if not due:
                return
            self._last[key] = tick
            self._send_batch(key, batch, meta)
        elif due:
            self._last[key] = tick
            self._enqueue((key, k, t, arr.copy(), dict(meta) if meta else meta))  # a stage may reuse both

    def close(self, timeout_s: float = 5.0) -> None:
        """Send the last partial batches, then stop the sender thread.

        Parameters
        ----------
        timeout_s : float, optional
            The longest wait for the queue and for the thread, in seconds each; default 5.
        """
        if self._closed:
            return
        self._closed = True
        for key, batch in list(self._batches.items()):
            if batch.n:
                self._send_batch(key, batch, {})
        if self._sender is not None:
            try:
                self._queue.put(None, timeout=timeout_s)
            except queue.Full:
                return
            self._sender.join(timeout_s)

    def _send_batch(self, key, batch: ViewBatch, meta: dict) -> None:
        rows, iterations, times = batch.take()
        self._enqueue(
            (key, iterations[-1], times[-1], rows, {**meta, "batch_iterations": iterations, "batch_time_s": times})
        )

    def _enqueue(self, item) -> None:
        if self._sender is None:
            self._sender = threading.Thread(target=self._send_loop, name="aosim-views", daemon=True)
            self._sender.start()
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    # ------------------------------------------------------------ sender thread
    def _send_loop(self) -> None:
        _name_os_thread("aosim-views")
        while True:
            item = self._queue.get()
            if item is None:
                return
            (name, port), k, t, arr, meta = item
            units, static = self._frame_meta[(name, port)]
            try:
                header = frames.make_header(
                    self.run_id, name, port, k, t, arr, units=units, meta={**static, **meta} if meta else static
                )
                self._pubs[(name, port)].put(frames.encode_frame(header, arr))
                self.sent += 1
            except Exception as exc:  # a view frame is never worth a failed run
                self.failed += 1
                if self.failed <= 3:
                    self.log(f"view frame {name}.{port} at iteration {k} not sent: {type(exc).__name__}: {exc}")
