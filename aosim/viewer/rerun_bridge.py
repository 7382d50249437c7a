"""Bridge from a running simulation's bus to Rerun: ``aosim view RUN``.

A viewer is a separate process and its own Zenoh peer: it connects to every endpoint of the run (from
the registry, or given), subscribes to ``aosim/<run_id>/view/**`` and logs what arrives to a Rerun
recording on two timelines, ``iteration`` (sequence, counts calibration iterations too) and
``sim_time`` (duration, the simulated loop time; 0 during calibration). Several viewers may attach at
once and at any time (the runtime only publishes large outputs while someone listens).

Entities (``<svc>``/``<port>`` are the producer's service and port names, so several WFSs/DMs work):

=================================  ==============================================================
``<svc>/<port>/<i>``               atmosphere layers (kind "atmosphere"), OPD in nm, one image per
                                   layer (``i`` = layer index; static label gives its height)
``<svc>/<port>``                   DM surface (kind "dm", (1, M, M)), OPD in nm; ``/<i>`` if several
``<svc>/<port>/<target>``          PSF (kind "psf"): log10(max(psf, 1e-12)), per target
``<svc>/<port>/<target>``          Strehl (kind "strehl"): scalar every iteration, per target
``<svc>/<port>``                   WFS spot mosaic (kind "image"), e⁻
``<svc>/<port>``                   slopes (kind "slopes"): 2-D arrows on the sub-aperture grid
``<svc>/<port>_xy``                slopes maps over the sub-aperture grid, x left and y right, mas
                                   (NaN outside the valid sub-apertures and in the column between)
``<svc>/<port>_rms``               residual: rms of the slopes (x and y together), mas, every iteration
``<svc>/<port>``                   DM state / commands (only with ``all_outputs``: they come every
                                   iteration, batched): the latest one, actuator map (nm) or bar chart
other kinds                        2-D/3-D arrays as images, ≤ 16 values as scalars, else bar charts
=================================  ==============================================================

Images are colour-mapped ``DepthImage``s (the archetype with a colormap and a value range). An
entity's first image (and any of a new size) is a whole row; later rows carry only the pixels and the
value range, and readers take the format and colormap from the latest row that has them (latest-at,
as Rerun's own viewer does).

Cost control: an image entity is logged at most ``image_hz`` times per second of wall time; frames
that come faster are skipped before they are even copied out of Zenoh ("decimated"), and an image
still waiting when a newer one arrives is replaced ("dropped": the viewer is behind). Series frames
(Strehl, slopes) are never dropped: they are queued (bounded; overflow is counted) and their scalars
are sent in columns (``send_columns``) every 0.5 s. The Zenoh callback only copies bytes; decoding and
logging happen in the main thread, so a slow viewer never holds the bus (whose view publishers block
when a subscriber's socket is full). A malformed frame is counted and skipped. ``kill -USR1`` pauses a
viewer (it leaves the bus, so the run stops sending to it, and keeps its recording), ``kill -USR2``
resumes it.

Servers bind to loopback: ``serve-web`` and ``spawn`` start the wheel's own ``rerun`` binary with
``--bind 127.0.0.1`` (the SDK's ``serve_web_viewer`` always binds 0.0.0.0), on ports checked free
first (a taken gRPC port only logs an error in Rerun and data would be silently lost).
"""

from __future__ import annotations

import collections
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import uuid
from pathlib import Path

import numpy as np

from aosim.errors import AosimError
from aosim.optics.propagation import layer_windows
from aosim.optics.units import RAD_TO_MAS
from aosim.ports import DMStateMeta, ImageMeta, SlopesMeta, StrehlMeta
from aosim.transport import frames
from aosim.transport.views import SMALL_BYTES   # outputs up to this size come every iteration, batched

MODES = ("spawn", "connect", "serve-web", "save")
SCALAR_FLUSH_S = 0.5               # scalar columns are sent this often
LOOP_S = 0.1                       # the main loop's period: logs what arrived, 10 times a second, ...
LOOP_PHASE_S = 0.02                # ... this long after each multiple of LOOP_S of the monotonic clock,
                                   # shortly after the runtime's view bursts (sent on the same grid)
DISCOVERY_S = 1.0                  # keys seen within this long of the last new one are the run's outputs
MAX_SERIES_QUEUE = 200_000         # series frames waiting to be decoded (~2 KiB each at most)
PSF_FLOOR = 1e-12                  # PSFs are logged as log10(max(psf, PSF_FLOOR))
SERIES_KINDS = {"strehl", "slopes"}
OPD_KINDS = {"atmosphere", "dm", "opd", "phase", "path", "path_opd", "residual", "residual_opd"}
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


def _import_rerun():
    try:
        import rerun as rr
    except ImportError as exc:  # the optional extra
        raise AosimError("aosim view needs rerun-sdk (pip install 'aosim[viewer]')") from exc
    return rr


def rerun_executable() -> str:
    """The ``rerun`` binary shipped in the rerun-sdk wheel (or on PATH)."""
    try:
        import rerun_cli
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    exe = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if not exe:
        raise AosimError("the rerun binary (from rerun-sdk) is not installed")
    return exe


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    s = socket.socket()
    try:
        s.bind((host, int(port)))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_port(host: str = "127.0.0.1") -> int:
    s = socket.socket()
    try:
        s.bind((host, 0))
        return s.getsockname()[1]
    finally:
        s.close()


def _wait_listening(port: int, host: str, proc: subprocess.Popen | None, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AosimError(f"the rerun server exited ({proc.returncode}) before listening on {host}:{port}")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise AosimError(f"nothing listens on {host}:{port} after {timeout_s:.0f} s")


def web_viewer_url(web_port: int, grpc_url: str, host: str = "127.0.0.1") -> str:
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def _entity_part(s) -> str:
    """A safe entity-path part (names come from manifests: keep them readable)."""
    out = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(s))
    return out or "_"


class _Stats:
    def __init__(self):
        self.received = 0
        self.malformed = 0
        self.logged: collections.Counter = collections.Counter()      # entity -> frames/values logged
        self.decimated: collections.Counter = collections.Counter()   # key -> skipped by image_hz
        self.dropped: collections.Counter = collections.Counter()     # key -> replaced while waiting
        self.series_overflow = 0
        self.errors: collections.Counter = collections.Counter()      # logging errors by type
        self.first_error: str | None = None

    def report(self) -> str:
        lines = [f"frames received {self.received}, malformed {self.malformed}, images dropped (behind) "
                 f"{sum(self.dropped.values())}, decimated (image_hz) {sum(self.decimated.values())}, "
                 f"series overflow {self.series_overflow}"]
        if self.errors:
            lines.append(f"logging errors {dict(self.errors)} (first: {self.first_error})")
        for ent in sorted(self.logged):
            lines.append(f"  {ent}: {self.logged[ent]}")
        if self.dropped:
            lines.append("  dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())))
        return "\n".join(lines)


_LOG10_2 = np.float32(np.log10(2.0))


def _log10_psf(psf: np.ndarray) -> np.ndarray:
    """log10(max(psf, PSF_FLOOR)) of a (N, N) float PSF as a new float32 array: through log2, which
    NumPy vectorises (0.3 ms for 256², against 0.7 ms for log10; relative difference ~1e-7)."""
    out = np.maximum(psf, np.float32(PSF_FLOOR), dtype=np.float32)
    np.log2(out, out=out)
    out *= _LOG10_2
    return out


class _Intake:
    """Runs in Zenoh's thread: copy bytes out, decimate images, never decode more than a header once."""

    def __init__(self, prefix: str, image_hz: float, stats: _Stats):
        self.prefix = prefix
        self.period = 1.0 / image_hz if image_hz > 0 else float("inf")
        self.stats = stats
        self.lock = threading.Lock()
        self.series: collections.deque = collections.deque()
        self.slots: dict[str, bytes] = {}
        self.last: dict[str, float] = {}
        self.classes: dict[str, str] = {}           # key -> "series" | "small" | "image"
        self.discovered_t: float | None = None       # when the last new key was seen

    def _classify(self, data: bytes) -> str:
        header, _ = frames.decode_header(data)
        kind = header.meta.get("kind")
        n = 1
        for d in header.shape:
            n *= d
        rows = header.meta.get("batch_iterations")
        if isinstance(rows, list) and rows and header.shape and header.shape[0] == len(rows):
            n //= len(rows)   # a batch of per-iteration rows: the class is that of one row, whatever the batch's length
        if kind in SERIES_KINDS or n <= 16:
            return "series"
        return "small" if n * np.dtype(header.dtype).itemsize <= SMALL_BYTES else "image"

    def __call__(self, sample) -> None:
        try:
            rel = str(sample.key_expr)[len(self.prefix):]
            payload = sample.payload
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
                if now - self.last.get(rel, -1e18) < self.period:
                    self.stats.decimated[rel] += 1
                    return
                self.last[rel] = now
                if rel in self.slots:
                    self.stats.dropped[rel] += 1
                self.slots[rel] = data if data is not None else payload.to_bytes()
        except Exception:  # never raise into Zenoh
            with self.lock:
                self.stats.malformed += 1

    def take(self) -> tuple[list, dict]:
        with self.lock:
            series = list(self.series)
            self.series.clear()
            slots, self.slots = self.slots, {}
        return series, slots


def _batch_index(header, arr: np.ndarray) -> tuple[list, list] | None:
    """(iterations, simulated times s) of a batched view frame — the runtime batches small outputs,
    one row of ``arr`` (n, *shape) per iteration, meta ``batch_iterations`` and ``batch_time_s`` —
    checked against the rows; None for a frame of one iteration. Raises FrameError if they disagree."""
    iterations = header.meta.get("batch_iterations")
    if iterations is None:
        return None
    times = header.meta.get("batch_time_s") or [header.time_s] * len(iterations)
    n = arr.shape[0] if arr.ndim else 0
    if not n or len(iterations) != n or len(times) != n:
        raise frames.FrameError(f"batch of {n} rows with {len(iterations)} iterations and {len(times)} times")
    return iterations, times


class _Row:
    """One iteration of a batched frame: the frame header with its own iteration and time."""

    def __init__(self, header, iteration: int, time_s: float):
        self.producer, self.port, self.meta = header.producer, header.port, header.meta
        self.iteration, self.time_s = iteration, time_s


class _Logger:
    """Turns decoded frames into Rerun entities (main thread only)."""

    def __init__(self, rr, rec, stats: _Stats, image_hz: float):
        self.rr = rr
        self.rec = rec
        self.stats = stats
        self.period = 1.0 / image_hz if image_hz > 0 else float("inf")
        self.columns: dict[str, tuple[list, list, list]] = {}
        self.last_image: dict[str, float] = {}
        self.static_done: set[str] = set()
        self.valid: dict[str, np.ndarray] = {}       # wfs service -> (n_subaps, n_subaps) bool
        self.arrow_scale: dict[str, float] = {}
        self.slope_grid: dict[str, tuple] = {}       # slopes entity -> (valid, arrow origins, map indices)
        self.last_series: dict[str, int] = {}
        self.slopes_shape: dict[str, tuple] = {}     # wfs service -> (n_subaps, n_valid)
        self.pending_series: dict[str, tuple] = {}   # latest series frame whose image part is due
        self.layout: dict[str, str] = {}             # entity -> "psf" | "image" | "bars" (blueprint)
        self.series_kind: dict[str, str | None] = {}
        self.first_image_t: float | None = None
        self.image_format: dict[str, tuple] = {}     # entity -> (shape, colormap) of its last whole row
        self._offsets: dict[int, object] = {}        # image bytes -> Arrow offsets buffer [0, bytes]
        self.arrow_origins: dict[str, np.ndarray] = {}   # slopes entity -> origins of its last whole row
        self.blueprint_sent: tuple | None = None
        self.blueprint_final = False

    # ---------------------------------------------------------------- layout
    def maybe_blueprint(self) -> None:
        """A default layout (PSFs and Strehl first), sent once the entities are known and again
        while new ones appear during the first 10 s (not later: it would undo the user's changes)."""
        if self.blueprint_final or self.first_image_t is None:
            return
        age = time.monotonic() - self.first_image_t
        if age < 1.0:
            return
        key = (tuple(sorted(self.layout.items())), tuple(sorted(self.series_kind.items(), key=str)))
        if age > 10.0:
            self.blueprint_final = True
        if key == self.blueprint_sent:
            return
        self.blueprint_sent = key
        self.rec.send_blueprint(self._blueprint(), make_active=True, make_default=True)

    def _blueprint(self):
        import rerun.blueprint as rrb
        psfs = [rrb.Spatial2DView(origin=p, name=f"PSF {p.rsplit('/', 1)[-1]} (log10)")
                for p, c in sorted(self.layout.items()) if c == "psf"]
        strehl_groups = sorted({p.rsplit("/", 1)[0] for p, k in self.series_kind.items() if k == "strehl"})
        series = [rrb.TimeSeriesView(origin=g, name="Strehl") for g in strehl_groups]
        series += [rrb.TimeSeriesView(origin=p, name=f"{p} (mas)") for p, k in sorted(self.series_kind.items())
                   if k == "slopes"]
        others = [p for p in sorted(self.series_kind) if self.series_kind[p] not in ("strehl", "slopes")]
        if others:
            series.append(rrb.TimeSeriesView(origin="/", contents=[f"+ {p}" for p in others], name="other scalars"))
        images = [rrb.Spatial2DView(origin=p, name=p) for p, c in sorted(self.layout.items()) if c == "image"]
        images += [rrb.BarChartView(origin=p, name=p) for p, c in sorted(self.layout.items()) if c == "bars"]
        left = [rrb.Grid(*psfs) if len(psfs) > 1 else psfs[0]] if psfs else []
        left += series
        parts = []
        if left:
            parts.append(rrb.Vertical(*left, row_shares=[3] + [1] * (len(left) - 1)) if len(left) > 1 else left[0])
        if images:
            parts.append(rrb.Grid(*images))
        root = rrb.Horizontal(*parts, column_shares=[2, 3]) if len(parts) == 2 else parts[0]
        return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))

    # ---------------------------------------------------------------- helpers
    def _time(self, header) -> None:
        self.rec.set_time("iteration", sequence=int(header.iteration))
        self.rec.set_time("sim_time", duration=float(header.time_s))

    def _log(self, path: str, archetype) -> None:
        self.rec.log(path, archetype)
        self.stats.logged[path] += 1

    def _scalars(self, path: str, kind, its: np.ndarray, ts: np.ndarray, values: np.ndarray) -> None:
        """Queue values (n,) at iterations (n,) and simulated times (n,) s for the next column send."""
        if path not in self.columns:
            self.series_kind[path] = kind
        chunks = self.columns.setdefault(path, ([], [], []))
        chunks[0].append(its)
        chunks[1].append(ts)
        chunks[2].append(np.asarray(values, dtype=np.float64))

    def _image(self, path: str, img: np.ndarray, colormap: str, lo: float | None = None,
               hi: float | None = None) -> None:
        img = np.ascontiguousarray(img, dtype=np.float32)
        if lo is None or hi is None:
            lo, hi = float(img.min()), float(img.max())
            if not (np.isfinite(lo) and np.isfinite(hi)):   # NaN outside a pupil, say: the finite range
                finite = img[np.isfinite(img)]
                lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        if not hi > lo:
            hi = lo + (abs(lo) * 1e-6 or 1e-12)
        if self.image_format.get(path) != (img.shape, colormap):
            # the entity's first image, or a new size: a whole, self-describing row
            self._log(path, self.rr.DepthImage(img, colormap=colormap, depth_range=(lo, hi)))
            self.image_format[path] = (img.shape, colormap)
        else:
            # format and colormap stand (Rerun reads them latest-at): only the pixels and range change,
            # which halves what a log costs (0.28 against 0.56 ms for 128²) — the viewer's largest cost
            self._log(path, self.rr.DepthImage.from_fields(buffer=self._buffer(img), depth_range=(lo, hi)))
        self.layout.setdefault(path, "image")
        if self.first_image_t is None:
            self.first_image_t = time.monotonic()

    def _buffer(self, img: np.ndarray):
        """The pixels of a C-contiguous image as Rerun's image-buffer component, wrapping the array's
        memory: Rerun's own conversion of an ndarray copies it three times (~0.1 ms of 0.37 for 256²).
        The list array is built from its buffers (offsets cached per size): a log then costs ~75 µs
        against ~110 µs with ``ListArray.from_arrays`` (warm, 256²; its Arrow export is slower)."""
        import pyarrow as pa
        n = img.nbytes
        offsets = self._offsets.get(n)
        if offsets is None:
            offsets = self._offsets[n] = pa.py_buffer(np.array([0, n], dtype=np.int32))
        batch = self.rr.components.ImageBufferBatch
        pixels = pa.Array.from_buffers(pa.uint8(), n, [None, pa.py_buffer(img)])
        return batch(pa.Array.from_buffers(batch._ARROW_DATATYPE, 1, [None, offsets], children=[pixels]))

    def _static_label(self, path: str, text: str) -> None:
        if path not in self.static_done:
            self.static_done.add(path)
            self.rec.log(path, self.rr.TextDocument(text), static=True)

    def flush_scalars(self) -> None:
        rr = self.rr
        for path, (its, ts, vals) in self.columns.items():
            if not its:
                continue
            its = np.concatenate(its)
            self.rec.send_columns(path, indexes=[rr.TimeColumn("iteration", sequence=its),
                                                 rr.TimeColumn("sim_time", duration=np.concatenate(ts))],
                                  columns=rr.Scalars.columns(scalars=np.concatenate(vals)))
            self.stats.logged[path] += len(its)
        self.columns = {path: ([], [], []) for path in self.columns}

    def _due(self, path: str) -> bool:
        now = time.monotonic()
        if now - self.last_image.get(path, -1e18) < self.period:
            return False
        self.last_image[path] = now
        return True

    # ---------------------------------------------------------------- frames
    def series(self, rel: str, data: bytes) -> None:
        """A time-series frame: one iteration, or a batch of rows (meta ``batch_iterations`` and
        ``batch_time_s``) handled as whole arrays — a viewer does no Python work per iteration."""
        header, arr = frames.decode_frame(data)
        if arr is None:
            raise frames.FrameError("lane frame on a view key")
        batch = _batch_index(header, arr)
        if batch is None:
            its = np.array([header.iteration], dtype=np.int64)
            ts = np.array([header.time_s], dtype=np.float64)
            rows = arr.reshape(1, -1)
        else:
            iterations, times = batch
            its = np.asarray(iterations, dtype=np.int64)
            ts = np.asarray(times, dtype=np.float64)
            rows = arr.reshape(arr.shape[0], -1)
        fresh = its > self.last_series.get(rel, -1)   # duplicates: two subscriptions overlap while narrowing
        if not fresh.all():
            its, ts, rows = its[fresh], ts[fresh], rows[fresh]
        if not its.size:
            return
        self.last_series[rel] = int(its.max())
        base = f"{_entity_part(header.producer)}/{_entity_part(header.port)}"
        kind = header.meta.get("kind")
        if kind == "strehl":
            names = StrehlMeta.from_meta(header.meta).targets
            for i in range(rows.shape[1]):
                name = names[i] if i < len(names) else i
                self._scalars(f"{base}/{_entity_part(name)}", kind, its, ts, rows[:, i])
        elif kind == "slopes":
            # sums of squares accumulated in float64, without a float64 copy of the rows
            rms = (np.sqrt(np.einsum("ij,ij->i", rows, rows, dtype=np.float64) / rows.shape[1]) * RAD_TO_MAS
                   if rows.shape[1] else np.zeros(len(its)))
            self.slopes_shape[_entity_part(header.producer)] = (SlopesMeta.from_meta(header.meta).n_subaps,
                                                                rows.shape[1] // 2)
            self._scalars(f"{base}_rms", kind, its, ts, rms)
            self.pending_series[base] = (_Row(header, int(its[-1]), float(ts[-1])), rows[-1])
        elif rows.shape[1] == 1:
            self._scalars(base, kind, its, ts, rows[:, 0].real)
        else:
            for i in range(rows.shape[1]):
                self._scalars(f"{base}/{i}", kind, its, ts, rows[:, i].real)

    def log_pending_series(self) -> None:
        for base, (header, arr) in list(self.pending_series.items()):
            if header.meta.get("kind") == "slopes" and self._due(base):
                del self.pending_series[base]
                self._time(header)
                self._slopes(base, header, arr)

    def _slopes(self, base: str, header, arr: np.ndarray) -> None:
        meta = SlopesMeta.from_meta(header.meta)
        S = meta.n_subaps
        n_valid = arr.size // 2
        valid = None
        if meta.valid is not None:
            valid = meta.valid.reshape(S, S) if S else None
        elif isinstance(S, int) and S * S == n_valid:
            valid = np.ones((S, S), dtype=bool)
        else:
            valid = self.valid.get(_entity_part(header.producer))
        if valid is None or int(valid.sum()) != n_valid:
            # grid not known (yet): the raw values, x then y, mas
            self._log(f"{base}_values", self.rr.BarChart(arr.astype(np.float32) * RAD_TO_MAS))
            self.layout[f"{base}_values"] = "bars"
            return
        grid = self.slope_grid.get(base)
        if grid is None or grid[0].shape != valid.shape or not np.array_equal(grid[0], valid):
            idx = np.argwhere(valid)                  # row-major, as the WFS orders its slopes
            origins = np.stack([idx[:, 1] + 0.5, idx[:, 0] + 0.5], axis=1).astype(np.float32)  # x = column
            n = valid.shape[1]
            # the x map left, the y map right, one NaN column between: one image, one colour scale
            flat = np.concatenate([idx[:, 0] * (2 * n + 1) + idx[:, 1], idx[:, 0] * (2 * n + 1) + n + 1 + idx[:, 1]])
            grid = self.slope_grid[base] = (valid.copy(), origins, flat)
        _, origins, flat = grid
        s_mas = arr.astype(np.float32) * np.float32(RAD_TO_MAS)    # x then y, (2 n_valid,)
        scale = self.arrow_scale.get(base)
        if scale is None:
            rms = float(np.sqrt(np.mean(np.square(s_mas, dtype=np.float64))) * np.sqrt(2.0))
            if rms > 0:
                scale = self.arrow_scale[base] = 0.5 / (3.0 * rms)   # 3 rms = half a sub-aperture
        vectors = np.stack([s_mas[:n_valid], s_mas[n_valid:]], axis=1) * np.float32(scale or 0.0)
        if self.arrow_origins.get(base) is origins:
            # the grid stands (read latest-at, as for image formats): only the vectors (41 against 74 µs)
            self._log(base, self.rr.Arrows2D.from_fields(vectors=vectors))
        else:
            self._log(base, self.rr.Arrows2D(origins=origins, vectors=vectors))
            self.arrow_origins[base] = origins
        self.layout[base] = "image"
        self.layout.pop(f"{base}_values", None)
        maps = np.full((valid.shape[0], 2 * valid.shape[1] + 1), np.nan, dtype=np.float32)
        maps.reshape(-1)[flat] = s_mas
        self._image(f"{base}_xy", maps, "spectral", float(s_mas.min()), float(s_mas.max()))

    def image(self, rel: str, data: bytes) -> None:  # noqa: C901 (known: issue #18 item 5 breaks it up)
        header, arr = frames.decode_frame(data)
        if arr is None:
            raise frames.FrameError("lane frame on a view key")
        batch = _batch_index(header, arr)
        if batch is not None:   # small outputs (DM state, commands) followed all the same: the latest row
            header, arr = _Row(header, int(batch[0][-1]), float(batch[1][-1])), arr[-1]
        kind = header.meta.get("kind")
        svc, port = _entity_part(header.producer), _entity_part(header.port)
        base = f"{svc}/{port}"
        self._time(header)
        if kind == "psf":
            names = ImageMeta.from_meta(header.meta).targets or ()
            cube = arr.reshape((-1,) + arr.shape[-2:])
            for i in range(cube.shape[0]):
                name = _entity_part(names[i] if i < len(names) else i)
                img = _log10_psf(cube[i])
                hi = float(img.max())
                self.layout[f"{base}/{name}"] = "psf"
                self._image(f"{base}/{name}", img, "inferno", max(hi - 6.0, np.log10(PSF_FLOOR)), hi)
        elif kind in OPD_KINDS and (arr.ndim in (2, 3) or header.meta.get("sizes_px")):
            sizes = header.meta.get("sizes_px")
            cube = layer_windows(arr, sizes) if sizes else arr.reshape((-1,) + arr.shape[-2:])
            heights = header.meta.get("heights_m") or []
            if kind != "atmosphere" and len(cube) == 1:
                self._image(base, cube[0] * 1e9, "viridis")
            else:
                for i in range(len(cube)):
                    path = f"{base}/{i}"
                    if i < len(heights):
                        self._static_label(f"{path}/info", f"layer {i} at {heights[i]} m, OPD in nm")
                    self._image(path, cube[i] * 1e9, "viridis")
        elif kind == "image" and arr.ndim == 2:
            self._image(base, arr, "inferno")
            if port == "spots":
                self._learn_valid(svc, arr)
        elif kind in ("dm_state", "commands") and arr.ndim == 1:
            n_act = DMStateMeta.from_meta(header.meta).n_actuators if kind == "dm_state" else None
            if isinstance(n_act, int) and n_act * n_act == arr.size:
                self._image(base, arr.reshape(n_act, n_act) * 1e9, "viridis")
            else:
                self._log(base, self.rr.BarChart(arr.astype(np.float32)))
                self.layout[base] = "bars"
        elif arr.ndim == 2 and np.isrealobj(arr):
            self._image(base, arr, "viridis")
        elif arr.ndim == 3 and np.isrealobj(arr):
            for i in range(arr.shape[0]):
                self._image(f"{base}/{i}", arr[i], "viridis")
        elif arr.ndim == 1 and np.isrealobj(arr):
            self._log(base, self.rr.BarChart(arr.astype(np.float32)))
            self.layout[base] = "bars"
        elif np.iscomplexobj(arr) and arr.ndim in (2, 3):
            cube = np.abs(arr).reshape((-1,) + arr.shape[-2:])
            for i in range(cube.shape[0]):
                self._image(f"{base}/{i}" if cube.shape[0] > 1 else base, cube[i], "viridis")
        else:
            self.stats.errors[f"unsupported {arr.dtype}{list(arr.shape)}"] += 1

    def _learn_valid(self, svc: str, mosaic: np.ndarray) -> None:
        """The mosaic has zeros outside valid sub-apertures: learn the slopes' grid from it (the view
        frames' meta carries ``n_subaps`` and ``n_valid`` but not the ``valid`` list)."""
        if svc in self.valid or svc not in self.slopes_shape:
            return
        S, n_valid = self.slopes_shape[svc]
        if not isinstance(S, int) or S <= 0 or mosaic.shape[0] % S or mosaic.shape[0] != mosaic.shape[1]:
            return
        P = mosaic.shape[0] // S
        flux = np.abs(mosaic.astype(np.float64)).reshape(S, P, S, P).sum(axis=(1, 3))
        if int((flux > 0).sum()) != n_valid:
            return          # e.g. calibration frames, noise: try again with the next mosaic
        self.valid[svc] = flux > 0


class _Guard:
    """While the viewer runs (main thread only): SIGINT/SIGTERM set ``stop``; SIGUSR1 sets ``pause``
    and SIGUSR2 clears it (where the platform has them). The old handlers are restored after."""

    def __init__(self, stop: threading.Event, pause: threading.Event):
        self.event, self.pause = stop, pause
        self.old: dict = {}
        self.signalled = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.old[sig] = signal.signal(sig, self._handler)
            for name, action in (("SIGUSR1", self.pause.set), ("SIGUSR2", self.pause.clear)):
                if hasattr(signal, name):
                    self.old[getattr(signal, name)] = signal.signal(getattr(signal, name),
                                                                    lambda signum, frame, a=action: a())
        return self

    def _handler(self, signum, frame):
        self.signalled = signum
        self.event.set()

    def __exit__(self, *exc):
        for sig, old in self.old.items():
            signal.signal(sig, old)


PRIORITIES = ("idle", "low", "normal")
LOW_NICENESS = 10


def lower_priority(priority: str) -> str:
    """Lower this process's CPU scheduling priority, for every thread it has and will create (the
    Rerun and Zenoh threads, and the Rerun server a viewer starts, inherit it). ``aosim view`` calls
    it before ``run_viewer``; the library function itself leaves its caller's priority alone.

    priority: "idle" — Linux SCHED_IDLE, a class below every niceness: the scheduler gives the process
        a CPU only when no normal task wants it, and a waking idle task never preempts one; "low" —
        niceness +10 (about a tenth of a normal task's share of a contested CPU); "normal" — unchanged.
    Returns the priority now in effect: "idle" falls back to "low" where SCHED_IDLE is not available
    (not Linux), "low" to "normal" where the niceness cannot be changed.
    """
    if priority not in PRIORITIES:
        raise AosimError(f"viewer priority {priority!r}: expected one of {', '.join(PRIORITIES)}")
    if priority == "idle" and hasattr(os, "SCHED_IDLE"):
        try:
            # a policy is per thread on Linux: set it on every thread that exists already
            for tid in (int(t) for t in os.listdir("/proc/self/task")):
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            return "idle"
        except (OSError, ValueError):
            pass
    if priority in ("idle", "low"):
        try:
            os.nice(LOW_NICENESS)
            return "low"
        except OSError:
            pass
    return "normal"


def _start_rerun_server(args: list[str], log) -> subprocess.Popen:
    env = dict(os.environ)
    env.setdefault("RERUN_ANALYTICS", "false")
    cmd = [rerun_executable(), *args]
    log(f"aosim view: starting {' '.join(cmd)}")
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, env=env)


def run_viewer(run: str, mode: str, target: str | None = None, duration_s: float | None = None,  # noqa: C901 (#18 item 5)
               image_hz: float = 10.0, endpoints: list[str] | None = None, *, bind: str = "127.0.0.1",
               grpc_port: int | None = None, web_port: int | None = None, memory_limit: str = "1GiB",
               keep_serving: bool | None = None, all_outputs: bool = False, connect_timeout_s: float = 20.0,
               log=None) -> int:
    """Subscribe to a running simulation's view keys and log them to Rerun until stopped.

    run: run id or name (registry), or the run id on another host when ``endpoints`` are given.
    mode: "spawn" (start the native viewer on ``bind``:``grpc_port``, default a free port; it stays open
        after this process ends), "connect" (``target`` = gRPC URL of a running viewer or server,
        default rerun+http://127.0.0.1:9876/proxy), "serve-web" (a gRPC server and the web viewer, both
        on ``bind``, ports ``grpc_port``/``web_port`` or free ones; prints the URL to open), "save"
        (``target`` = the .rrd file).
    duration_s: stop after this many seconds of wall time; otherwise on SIGINT/SIGTERM, or when the run
        has ended (every peer gone for 2 s; serve-web keeps serving until stopped unless keep_serving
        is False). SIGUSR1 pauses the viewer: it leaves the bus (undeclares its subscriptions, so the
        run stops sending to it) but keeps its recording, server and connection; SIGUSR2 resumes it.
        What the run published meanwhile is not seen (a gap in the time series).
    image_hz: at most this many images per entity per second (0: none; scalars are never decimated).
    all_outputs: keep following every output; by default, once the outputs are known (1 s after the
        last new one), small vectors published every iteration that are not time series (DM state,
        reconstructor commands) are dropped from the subscription, so the run stops sending them.
    memory_limit: the Rerun server's buffer (serve-web) / the native viewer's memory limit (spawn).

    Prints to stderr what it connected to and, at the end, the counts (frames logged per entity,
    dropped, malformed). Returns 0 (also after Ctrl-C: a clean stop); raises AosimError on bad input.
    """
    import zenoh

    from aosim.transport.bus import zenoh_config
    from aosim.control.registry import client_session_trust, find

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if mode not in MODES:
        raise AosimError(f"view mode {mode!r}: expected one of {', '.join(MODES)}")
    if mode == "save" and not target:
        raise AosimError("view --save needs a file name (FILE.rrd)")
    if duration_s is not None and not duration_s > 0:
        raise AosimError(f"duration {duration_s}: expected > 0 s")
    if not image_hz >= 0:
        raise AosimError(f"image rate {image_hz}: expected ≥ 0 Hz (0: no images)")
    if endpoints:
        run_id, name, info = run, run, None
        try:
            info = find(run)
            run_id, name = info["run_id"], info["name"]
        except AosimError:
            pass
    else:
        info = find(run)
        run_id, name, endpoints = info["run_id"], info["name"], list(info["endpoints"])
    trust = client_session_trust(run_id, info)   # the run's client credential (docs/security.md)
    if keep_serving is None:
        keep_serving = mode == "serve-web"

    rr = _import_rerun()
    stats = _Stats()
    stop, pause = threading.Event(), threading.Event()
    server: subprocess.Popen | None = None
    session = None
    rec = rr.RecordingStream("aosim", recording_id=str(uuid.uuid4()))
    t0, cpu0 = time.monotonic(), time.process_time()
    with _Guard(stop, pause) as guard:
        try:
            # ---------------------------------------------------------------- the Rerun sink
            if mode == "save":
                path = Path(target)
                if not path.parent.exists():
                    raise AosimError(f"cannot save to {path}: {path.parent} does not exist")
                rec.save(str(path))
                where = f"saving to {path}"
            elif mode == "connect":
                url = target or DEFAULT_CONNECT_URL
                rec.connect_grpc(url)
                where = f"sending to the Rerun viewer at {url}"
            else:
                gport = int(grpc_port) if grpc_port else free_port(bind)
                if not port_free(gport, bind):
                    raise AosimError(f"gRPC port {bind}:{gport} is taken (Rerun would only log an error)")
                if mode == "serve-web":
                    wport = int(web_port) if web_port else free_port(bind)
                    if wport == gport or not port_free(wport, bind):
                        raise AosimError(f"web port {bind}:{wport} is taken")
                    server = _start_rerun_server(["--serve-web", "--bind", bind, "--port", str(gport),
                                                  "--web-viewer-port", str(wport),
                                                  "--server-memory-limit", memory_limit], log)
                    _wait_listening(gport, bind if bind not in ("0.0.0.0", "::") else "127.0.0.1", server)
                    _wait_listening(wport, bind if bind not in ("0.0.0.0", "::") else "127.0.0.1", server)
                    url = f"rerun+http://{'127.0.0.1' if bind in ('0.0.0.0', '::') else bind}:{gport}/proxy"
                    rec.connect_grpc(url)
                    where = (f"serving the web viewer: open {web_viewer_url(wport, url, '127.0.0.1' if bind in ('0.0.0.0', '::') else bind)}"
                             f" (gRPC {url})")
                else:  # spawn: the native viewer, detached, keeps the data after we exit
                    proc = _start_rerun_server(["--bind", bind, "--port", str(gport), "--memory-limit",
                                                memory_limit, "--expect-data-soon"], log)
                    _wait_listening(gport, "127.0.0.1" if bind in ("0.0.0.0", "::") else bind, proc)
                    url = f"rerun+http://{'127.0.0.1' if bind in ('0.0.0.0', '::') else bind}:{gport}/proxy"
                    rec.connect_grpc(url)
                    where = f"spawned the native Rerun viewer (pid {proc.pid}, {url})"
            rec.send_recording_name(f"{name} ({run_id})")
            rec.log("run", rr.TextDocument(f"run {run_id} ({name}), bus {', '.join(endpoints)}"), static=True)

            # ---------------------------------------------------------------- the bus
            prefix = f"aosim/{run_id}/view/"
            intake = _Intake(prefix, image_hz, stats)
            logger = _Logger(rr, rec, stats, image_hz)
            # shared memory with the run's processes on this host (Zenoh falls back to the network for
            # other hosts): a 256 KiB view frame then costs its publisher ~0.1 ms instead of ~0.25 ms
            # over loopback TCP, and the viewer no socket reads
            session = zenoh.open(zenoh_config(listen=[], connect=list(endpoints), shm=True, trust=trust))
            following = ["**"]                 # key expressions under prefix: every output until narrowed
            subscribers = [session.declare_subscriber(prefix + "**", intake)]
            narrowed, paused = all_outputs, False
            log(f"aosim view: run {run_id} ({name}) on {', '.join(endpoints)}; {where}")

            # ---------------------------------------------------------------- the loop
            last_flush = time.monotonic()
            last_peer_check = 0.0
            had_peers, gone_since, ended = False, None, False
            while not stop.is_set():
                now = time.monotonic()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                stop.wait(LOOP_S - (time.monotonic() - LOOP_PHASE_S) % LOOP_S)
                _log_arrivals(intake, logger, stats)
                _guarded(stats, logger.log_pending_series)
                _guarded(stats, logger.maybe_blueprint)
                if not narrowed and intake.discovered_t is not None and now - intake.discovered_t > DISCOVERY_S:
                    # small vectors sent every iteration that nothing here plots as a time series (DM
                    # state, commands) would cost the run an encode and a send per iteration per viewer:
                    # follow the other keys one by one instead of the wildcard
                    narrowed = True
                    with intake.lock:
                        classes = dict(intake.classes)
                    skip = sorted(rel for rel, c in classes.items() if c == "small")
                    log(f"aosim view: following {len(classes) - len(skip)} outputs")
                    if skip:
                        following = sorted(rel for rel, c in classes.items() if c != "small")
                        if not paused:
                            subscribers = _resubscribe(session, intake, prefix, subscribers, following)
                        log(f"aosim view: not following {', '.join(skip)} (per-iteration vectors; "
                            "all_outputs=True shows them); outputs that appear later are not seen")
                if pause.is_set() != paused:
                    # SIGUSR1/SIGUSR2: leave the bus or come back without losing the recording. Zenoh
                    # stops delivering at once; the run stops building the frames within 0.5 s (its
                    # subscriber check) and, on resume, sends again within 0.5 s + bus.view_interval_s
                    paused = pause.is_set()
                    subscribers = _resubscribe(session, intake, prefix, subscribers, [] if paused else following)
                    log(f"aosim view: {'paused (SIGUSR2 resumes)' if paused else 'resumed'}")
                now = time.monotonic()
                if now - last_flush >= SCALAR_FLUSH_S:
                    _guarded(stats, logger.flush_scalars)
                    last_flush = now
                if now - last_peer_check >= 0.5 and not ended:
                    last_peer_check = now
                    n_peers = len(list(session.info.peers_zid()))
                    if n_peers:
                        had_peers, gone_since = True, None
                    elif had_peers:
                        gone_since = gone_since or now
                        if now - gone_since > 2.0:
                            ended = True
                            log(f"aosim view: run {run_id} has ended")
                            if not keep_serving:
                                break
                            log("aosim view: still serving what was logged; Ctrl-C to stop")
                    elif now - t0 > connect_timeout_s:
                        raise AosimError(f"no participant of run {run_id} reachable at {', '.join(endpoints)} "
                                         f"after {connect_timeout_s:.0f} s")
            # drain what already arrived, then flush everything to the sink
            _log_arrivals(intake, logger, stats)
            _guarded(stats, logger.flush_scalars)
        finally:
            if session is not None:
                try:
                    session.close()
                except Exception:
                    pass
            try:
                rec.flush(timeout_sec=10.0)
            except Exception:
                pass
            try:
                rec.disconnect()
            except Exception:
                pass
            if server is not None:
                server.terminate()
                try:
                    server.wait(5)
                except subprocess.TimeoutExpired:
                    server.kill()
                    server.wait()
        why = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}.get(guard.signalled, "")
        cpu = time.process_time() - cpu0
        log(f"aosim view: stopped{' on ' + why if why else ''} after {time.monotonic() - t0:.1f} s "
            f"(viewer CPU {cpu:.1f} s)\n" + stats.report())
    return 0


def _resubscribe(session, intake, prefix: str, subscribers: list, keys: list[str]) -> list:
    """Subscribe ``intake`` to ``prefix`` + each of ``keys`` first, then undeclare ``subscribers`` (so no
    frame of a key kept is missed in between); returns the new subscribers."""
    new = [session.declare_subscriber(prefix + key, intake) for key in keys]
    for sub in subscribers:
        sub.undeclare()
    return new


def _log_arrivals(intake, logger, stats: _Stats) -> None:
    """Log what the Zenoh thread queued: every scalar frame, the latest of each image."""
    series, slots = intake.take()
    for rel, data in series:
        _guarded(stats, logger.series, rel, data)
    for rel, data in slots.items():
        _guarded(stats, logger.image, rel, data)


def _guarded(stats: _Stats, fn, *args) -> None:
    try:
        fn(*args)
    except frames.FrameError:
        stats.malformed += 1
    except Exception as exc:   # a bad frame must never stop the viewer
        stats.errors[type(exc).__name__] += 1
        if stats.first_error is None:
            stats.first_error = f"{type(exc).__name__}: {exc}"
