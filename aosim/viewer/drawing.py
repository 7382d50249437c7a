"""Turning view frames into Rerun entities (the viewer's main thread only).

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
as Rerun's own viewer does). Scalars are queued and sent in columns (``send_columns``) every
SCALAR_FLUSH_S.
"""

from __future__ import annotations

import time

import numpy as np

from aosim.optics.propagation import layer_windows
from aosim.optics.units import RAD_TO_MAS
from aosim.ports import DMStateMeta, ImageMeta, SlopesMeta, StrehlMeta
from aosim.transport import frames
from aosim.viewer.decimation import RateGate
from aosim.viewer.intake import Stats

SCALAR_FLUSH_S = 0.5  # scalar columns are sent this often
PSF_FLOOR = 1e-12  # PSFs are logged as log10(max(psf, PSF_FLOOR))
OPD_KINDS = {"atmosphere", "dm", "opd", "phase", "path", "path_opd", "residual", "residual_opd"}


def _entity_part(s) -> str:
    """Return a safe entity-path part (names come from manifests: keep them readable)."""
    out = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(s))
    return out or "_"


_LOG10_2 = np.float32(np.log10(2.0))


def _log10_psf(psf: np.ndarray) -> np.ndarray:
    """Return log10(max(psf, PSF_FLOOR)) of a (N, N) float PSF as a new float32 array.

    Computed through log2, which NumPy vectorises (0.3 ms for 256², against 0.7 ms for log10;
    relative difference ~1e-7).
    """
    out = np.maximum(psf, np.float32(PSF_FLOOR), dtype=np.float32)
    np.log2(out, out=out)
    out *= _LOG10_2
    return out


def _batch_index(header, arr: np.ndarray) -> tuple[list, list] | None:
    """Return (iterations, simulated times s) of a batched view frame, checked against the rows.

    The runtime batches small outputs: one row of ``arr`` (n, *shape) per iteration, meta
    ``batch_iterations`` and ``batch_time_s``. None for a frame of one iteration. Raises FrameError
    if they disagree.
    """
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


class Drawing:
    """Turn decoded frames into Rerun entities (main thread only).

    Parameters
    ----------
    rr : module
        The ``rerun`` module.
    rec : rerun.RecordingStream
        The recording the entities are logged to.
    stats : aosim.viewer.intake.Stats
        The viewer's counts (entities logged, errors).
    image_hz : float
        At most this many drawings of a slopes entity's latest row (arrows and maps) per second;
        other images are decimated in the intake (``intake.Intake``).
    """

    def __init__(self, rr, rec, stats: Stats, image_hz: float):
        self.rr = rr
        self.rec = rec
        self.stats = stats
        self.gate = RateGate(image_hz)
        self.columns: dict[str, tuple[list, list, list]] = {}
        self.static_done: set[str] = set()
        self.valid: dict[str, np.ndarray] = {}  # wfs service -> (n_subaps, n_subaps) bool
        self.arrow_scale: dict[str, float] = {}
        self.slope_grid: dict[str, tuple] = {}  # slopes entity -> (valid, arrow origins, map indices)
        self.last_series: dict[str, int] = {}
        self.slopes_shape: dict[str, tuple] = {}  # wfs service -> (n_subaps, n_valid)
        self.pending_series: dict[str, tuple] = {}  # latest series frame whose image part is due
        self.layout: dict[str, str] = {}  # entity -> "psf" | "image" | "bars" (blueprint)
        self.series_kind: dict[str, str | None] = {}
        self.first_image_t: float | None = None
        self.image_format: dict[str, tuple] = {}  # entity -> (shape, colormap) of its last whole row
        self._offsets: dict[int, object] = {}  # image bytes -> Arrow offsets buffer [0, bytes]
        self.arrow_origins: dict[str, np.ndarray] = {}  # slopes entity -> origins of its last whole row
        self.blueprint_sent: tuple | None = None
        self.blueprint_final = False

    # ---------------------------------------------------------------- layout
    def maybe_blueprint(self) -> None:
        """Send a default layout (PSFs and Strehl first) once the entities are known.

        It is sent again while new ones appear during the first 10 s (not later: it would undo the
        user's changes).
        """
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

        psfs = [
            rrb.Spatial2DView(origin=p, name=f"PSF {p.rsplit('/', 1)[-1]} (log10)")
            for p, c in sorted(self.layout.items())
            if c == "psf"
        ]
        strehl_groups = sorted({p.rsplit("/", 1)[0] for p, k in self.series_kind.items() if k == "strehl"})
        series = [rrb.TimeSeriesView(origin=g, name="Strehl") for g in strehl_groups]
        series += [
            rrb.TimeSeriesView(origin=p, name=f"{p} (mas)")
            for p, k in sorted(self.series_kind.items())
            if k == "slopes"
        ]
        others = [p for p in sorted(self.series_kind) if self.series_kind[p] not in ("strehl", "slopes")]
        if others:
            series.append(rrb.TimeSeriesView(origin="/", contents=[f"+ {p}" for p in others], name="other scalars"))
        images: list[rrb.View] = [
            rrb.Spatial2DView(origin=p, name=p) for p, c in sorted(self.layout.items()) if c == "image"
        ]
        images += [rrb.BarChartView(origin=p, name=p) for p, c in sorted(self.layout.items()) if c == "bars"]
        left: list[rrb.View | rrb.Container] = [rrb.Grid(*psfs) if len(psfs) > 1 else psfs[0]] if psfs else []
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

    def _image(
        self, path: str, img: np.ndarray, colormap: str, lo: float | None = None, hi: float | None = None
    ) -> None:
        img = np.ascontiguousarray(img, dtype=np.float32)
        if lo is None or hi is None:
            lo, hi = float(img.min()), float(img.max())
            if not (np.isfinite(lo) and np.isfinite(hi)):  # NaN outside a pupil, say: the finite range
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
        """Return the pixels of a C-contiguous image as Rerun's image-buffer component, wrapping its memory.

        Rerun's own conversion of an ndarray copies it three times (~0.1 ms of 0.37 for 256²).
        The list array is built from its buffers (offsets cached per size): a log then costs ~75 µs
        against ~110 µs with ``ListArray.from_arrays`` (warm, 256²; its Arrow export is slower).
        """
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
        """Send the queued scalars of every entity in columns (``send_columns``), on both timelines."""
        rr = self.rr
        for path, (its, ts, vals) in self.columns.items():
            if not its:
                continue
            iterations = np.concatenate(its)
            self.rec.send_columns(
                path,
                indexes=[
                    rr.TimeColumn("iteration", sequence=iterations),
                    rr.TimeColumn("sim_time", duration=np.concatenate(ts)),
                ],
                columns=rr.Scalars.columns(scalars=np.concatenate(vals)),
            )
            self.stats.logged[path] += len(iterations)
        self.columns = {path: ([], [], []) for path in self.columns}

    def _due(self, path: str) -> bool:
        return self.gate.due(path, time.monotonic())

    # ---------------------------------------------------------------- frames
    def series(self, rel: str, data: bytes) -> None:
        """Queue the scalars of a time-series frame.

        One iteration, or a batch of rows (meta ``batch_iterations`` and ``batch_time_s``) handled
        as whole arrays — a viewer does no Python work per iteration. Strehl per target, slopes as
        their rms in mas (and their latest row kept for the arrows), other values one entity each.

        Parameters
        ----------
        rel : str
            The output, ``"<svc>/<port>"``.
        data : bytes
            The encoded view frame.

        Raises
        ------
        aosim.transport.frames.FrameError
            For a malformed frame, a lane frame, or a batch whose rows and meta disagree.
        """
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
        fresh = its > self.last_series.get(rel, -1)  # duplicates: two subscriptions overlap while narrowing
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
            rms = (
                np.sqrt(np.einsum("ij,ij->i", rows, rows, dtype=np.float64) / rows.shape[1]) * RAD_TO_MAS
                if rows.shape[1]
                else np.zeros(len(its))
            )
            self.slopes_shape[_entity_part(header.producer)] = (
                SlopesMeta.from_meta(header.meta).n_subaps,
                rows.shape[1] // 2,
            )
            self._scalars(f"{base}_rms", kind, its, ts, rms)
            self.pending_series[base] = (_Row(header, int(its[-1]), float(ts[-1])), rows[-1])
        elif rows.shape[1] == 1:
            self._scalars(base, kind, its, ts, rows[:, 0].real)
        else:
            for i in range(rows.shape[1]):
                self._scalars(f"{base}/{i}", kind, its, ts, rows[:, i].real)

    def log_pending_series(self) -> None:
        """Draw the latest slopes row of each slopes entity whose image rate allows it (arrows and maps)."""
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
            idx = np.argwhere(valid)  # row-major, as the WFS orders its slopes
            origins = np.stack([idx[:, 1] + 0.5, idx[:, 0] + 0.5], axis=1).astype(np.float32)  # x = column
            n = valid.shape[1]
            # the x map left, the y map right, one NaN column between: one image, one colour scale
            flat = np.concatenate([idx[:, 0] * (2 * n + 1) + idx[:, 1], idx[:, 0] * (2 * n + 1) + n + 1 + idx[:, 1]])
            grid = self.slope_grid[base] = (valid.copy(), origins, flat)
        _, origins, flat = grid
        s_mas = arr.astype(np.float32) * np.float32(RAD_TO_MAS)  # x then y, (2 n_valid,)
        scale = self.arrow_scale.get(base)
        if scale is None:
            rms = float(np.sqrt(np.mean(np.square(s_mas, dtype=np.float64))) * np.sqrt(2.0))
            if rms > 0:
                scale = self.arrow_scale[base] = 0.5 / (3.0 * rms)  # 3 rms = half a sub-aperture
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

    def image(self, rel: str, data: bytes) -> None:
        """Draw the latest frame of an image-like output by its kind.

        Parameters
        ----------
        rel : str
            The output, ``"<svc>/<port>"``.
        data : bytes
            The encoded view frame (a batched frame's latest row stands for the whole).

        Raises
        ------
        aosim.transport.frames.FrameError
            For a malformed frame, a lane frame, or a batch whose rows and meta disagree.
        """
        header: frames.FrameHeader | _Row  # a batched frame's latest row stands for the whole
        header, arr = frames.decode_frame(data)
        if arr is None:
            raise frames.FrameError("lane frame on a view key")
        batch = _batch_index(header, arr)
        if batch is not None:  # small outputs (DM state, commands) followed all the same: the latest row
            header, arr = _Row(header, int(batch[0][-1]), float(batch[1][-1])), arr[-1]
        kind = header.meta.get("kind")
        svc, port = _entity_part(header.producer), _entity_part(header.port)
        base = f"{svc}/{port}"
        self._time(header)
        if kind == "psf":
            self._psf(base, header, arr)
        elif kind in OPD_KINDS and (arr.ndim in (2, 3) or header.meta.get("sizes_px")):
            self._opd(base, kind, header, arr)
        elif kind == "image" and arr.ndim == 2:
            self._image(base, arr, "inferno")
            if port == "spots":
                self._learn_valid(svc, arr)
        elif kind in ("dm_state", "commands") and arr.ndim == 1:
            self._commands(base, kind, header, arr)
        else:
            self._other(base, arr)

    def _psf(self, base: str, header, arr: np.ndarray) -> None:
        """Draw a PSF cube (T, N, N): one log10 image per target, 6 decades below its peak."""
        names = ImageMeta.from_meta(header.meta).targets or ()
        cube = arr.reshape((-1,) + arr.shape[-2:])
        for i in range(cube.shape[0]):
            name = _entity_part(names[i] if i < len(names) else i)
            img = _log10_psf(cube[i])
            hi = float(img.max())
            self.layout[f"{base}/{name}"] = "psf"
            self._image(f"{base}/{name}", img, "inferno", max(hi - 6.0, np.log10(PSF_FLOOR)), hi)

    def _opd(self, base: str, kind: str, header, arr: np.ndarray) -> None:
        """Draw OPD in m as nm: one image per layer (a flat stack with ``sizes_px``, or (L, M, M))."""
        sizes = header.meta.get("sizes_px")
        cube = layer_windows(arr, sizes) if sizes else arr.reshape((-1,) + arr.shape[-2:])
        heights = header.meta.get("heights_m") or []
        if kind != "atmosphere" and len(cube) == 1:
            self._image(base, cube[0] * 1e9, "viridis")
            return
        for i in range(len(cube)):
            path = f"{base}/{i}"
            if i < len(heights):
                self._static_label(f"{path}/info", f"layer {i} at {heights[i]} m, OPD in nm")
            self._image(path, cube[i] * 1e9, "viridis")

    def _commands(self, base: str, kind: str, header, arr: np.ndarray) -> None:
        """Draw a DM state on a square actuator grid as a map in nm, else (commands) a bar chart."""
        n_act = DMStateMeta.from_meta(header.meta).n_actuators if kind == "dm_state" else None
        if isinstance(n_act, int) and n_act * n_act == arr.size:
            self._image(base, arr.reshape(n_act, n_act) * 1e9, "viridis")
        else:
            self._log(base, self.rr.BarChart(arr.astype(np.float32)))
            self.layout[base] = "bars"

    def _other(self, base: str, arr: np.ndarray) -> None:
        """Draw an output of no known kind: 2-D/3-D arrays as images (moduli if complex), 1-D as bars."""
        if arr.ndim == 2 and np.isrealobj(arr):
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
        """Learn the slopes' grid from the spot mosaic, which has zeros outside valid sub-apertures.

        The view frames' meta carries ``n_subaps`` and ``n_valid`` but not the ``valid`` list.
        """
        if svc in self.valid or svc not in self.slopes_shape:
            return
        S, n_valid = self.slopes_shape[svc]
        if not isinstance(S, int) or S <= 0 or mosaic.shape[0] % S or mosaic.shape[0] != mosaic.shape[1]:
            return
        P = mosaic.shape[0] // S
        flux = np.abs(mosaic.astype(np.float64)).reshape(S, P, S, P).sum(axis=(1, 3))
        if int((flux > 0).sum()) != n_valid:
            return  # e.g. calibration frames, noise: try again with the next mosaic
        self.valid[svc] = flux > 0
