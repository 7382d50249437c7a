"""`aosim view`: the Rerun bridge against real runs on a real bus (late join, .rrd read back, web viewer
in headless Chromium, several viewers at once).

Needs rerun-sdk (the ``viewer`` extra; skipped with the reason printed if it is not installed) and, for
the browser test, Debian's ``chromium`` (skipped with the reason printed if absent).
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
import uuid
from pathlib import Path

import numpy as np
import pytest

from aosim.compose.manifest import load_manifest
from tests.helpers import COMPOSE, HANG_GUARD_S, REPLY_GUARD_S, ROOT, start_up, stop_process, wait_registered

rr = pytest.importorskip("rerun", reason="rerun-sdk (the 'viewer' extra) is not installed")


# ------------------------------------------------------------------------------------------ helpers
def _skip(reason: str):
    print(f"SKIP: {reason}", file=sys.stderr)
    pytest.skip(reason)


@pytest.fixture
def env(tmp_path):
    """A private registry and calibration cache: the run calibrates (non-zero calibration_iterations)."""
    e = dict(os.environ)
    e["AOSIM_RUNTIME_DIR"] = str(tmp_path / "runs")
    e["AOSIM_CACHE"] = str(tmp_path / "cache")
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _registered(env, run_id: str) -> dict | None:
    f = Path(env["AOSIM_RUNTIME_DIR"]) / f"{run_id}.json"
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def live_run(env, out: Path, manifest: str = "scao-8m.toml", iterations: int = 20000):
    """A background `aosim up` run; yields (run_id, proc); SIGINT + wait afterwards (killed if stuck)."""
    run_id = f"viewtest-{uuid.uuid4().hex[:6]}"
    proc = start_up(
        COMPOSE / manifest,
        out,
        "--single-process",
        "--quiet",
        "--iterations",
        iterations,
        "--run-id",
        run_id,
        env=env,
        log=out.parent / f"{run_id}.log",
    )
    try:
        wait_registered(proc, env["AOSIM_RUNTIME_DIR"], run_id, GUARD_S)  # a hang guard
        yield run_id, proc
    finally:
        stop_process(proc)


GUARD_S = HANG_GUARD_S  # hang guards only: waits here end on observed progress


def wait_loop_iterations(env, run_id: str, proc, n: int) -> int:
    """Wait (on the run's status, no fixed time) until the run has finished ``n`` loop iterations
    after its calibration; returns the iteration (calibration included) it reports then."""
    from aosim.control.client import connect

    info = _registered(env, run_id)
    deadline = time.monotonic() + GUARD_S
    with connect(
        run_id, endpoints=info["endpoints"], credential=info.get("client_credential"), timeout_s=REPLY_GUARD_S
    ) as sim:
        while (st := min(sim.status(), key=lambda s: s["iteration"]))["loop_iteration"] < n:
            assert proc.poll() is None, f"the run exited early ({proc.returncode})"
            assert time.monotonic() < deadline, f"the run never reached loop iteration {n}"
            time.sleep(0.05)
    return st["iteration"]


def wait_advance(env, run_id: str, proc, n: int) -> None:
    """Wait (on the run's status, no fixed time) until every process is ``n`` iterations further."""
    from aosim.control.client import connect

    info = _registered(env, run_id)
    deadline = time.monotonic() + GUARD_S
    with connect(
        run_id, endpoints=info["endpoints"], credential=info.get("client_credential"), timeout_s=REPLY_GUARD_S
    ) as sim:
        k0 = min(s["iteration"] for s in sim.status())
        while min(s["iteration"] for s in sim.status()) < k0 + n:
            assert proc.poll() is None, f"the run exited early ({proc.returncode})"
            assert time.monotonic() < deadline, f"the run never moved {n} iterations on"
            time.sleep(0.05)


def run_on(env, run_id: str, proc, n: int, since: float, at_least_s: float) -> None:
    """Wait until every process is ``n`` iterations further and ``at_least_s`` have passed since ``since``.

    Views are batched and images decimated on the wall clock (``bus.view_interval_s``, the viewer's
    ``image_hz``): on a fast machine ``n`` iterations can take fewer periods than a count of batches or
    images needs, so the run also goes on for a lower bound of time (not a delivery deadline).
    """
    wait_advance(env, run_id, proc, n)
    while time.monotonic() - since < at_least_s:
        wait_advance(env, run_id, proc, 10)


#: six view periods of scao-8m (views go out once per bus.view_interval_s): room for >= 5 batches
SIX_VIEW_PERIODS_S = 6 * load_manifest(COMPOSE / "scao-8m.toml").bus.view_interval_s


def stop_run(proc) -> int:
    proc.send_signal(signal.SIGINT)
    return proc.wait(HANG_GUARD_S)


def _tail(path, n=3000) -> str:
    try:
        return Path(path).read_text()[-n:]
    except OSError:
        return ""


def viewer_proc(env, run_id: str, mode: str, target: str | None = None, duration_s: float = 6.0, **kw):
    args = ", ".join(f"{k}={v!r}" for k, v in kw.items())
    code = (
        "import sys; from aosim.viewer.rerun_bridge import run_viewer; "
        f"sys.exit(run_viewer({run_id!r}, {mode!r}, target={target!r}, duration_s={duration_s!r}"
        f"{', ' + args if args else ''}))"
    )
    return subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(proc, timeout=HANG_GUARD_S) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"the viewer did not stop in time:\n{err}")
    return proc.returncode, err


def read_rrd(path: Path) -> dict[str, list]:
    """{entity path: [record batches]} of an .rrd file (rerun.chunk, pyarrow)."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream().collect().stream():
        out.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())
    return out


def scalars(batches) -> dict[int, float]:
    """{iteration: value} of a Scalars entity."""
    got: dict[int, float] = {}
    for rb in batches:
        if "Scalars:scalars" not in rb.schema.names:
            continue
        its = rb.column("iteration").to_pylist()
        vals = rb.column("Scalars:scalars").to_pylist()
        for k, v in zip(its, vals):
            assert k not in got, f"iteration {k} logged twice"
            got[k] = v[0]
    return got


def depth_images(batches) -> list[tuple[int, np.ndarray]]:
    """[(iteration, float32 image)] of a DepthImage entity (we log float32 only). Only an entity's
    first row (and one of a new size) carries the format: later rows take it latest-at, as Rerun does."""
    rows = []
    for rb in batches:
        if "DepthImage:buffer" not in rb.schema.names:
            continue
        its = rb.column("iteration").to_pylist()
        bufs = rb.column("DepthImage:buffer").to_pylist()
        fmts = (
            rb.column("DepthImage:format").to_pylist() if "DepthImage:format" in rb.schema.names else [None] * len(its)
        )
        rows += [(k, b, f) for k, b, f in zip(its, bufs, fmts) if b]
    out, fmt = [], None
    for k, b, f in sorted(rows, key=lambda r: r[0]):
        fmt = f[0] if f else fmt
        assert fmt is not None, f"image at iteration {k} before any row with a format"
        out.append((k, np.frombuffer(bytes(b[0]), dtype=np.float32).reshape(fmt["height"], fmt["width"])))
    return out


# ------------------------------------------------------------------------------------- 1. save + read
def test_saved_rrd_matches_the_run(env, tmp_path):
    out = tmp_path / "out"
    rrd = tmp_path / "view.rrd"
    with live_run(env, out) as (run_id, proc):
        wait_loop_iterations(env, run_id, proc, 100)  # late join: the run is well under way
        assert proc.poll() is None
        viewer_started = time.monotonic()
        v = viewer_proc(env, run_id, "save", str(rrd), duration_s=GUARD_S)
        # on observed progress, not a fixed recording time: once it follows, the run does 400
        # iterations more (> 200 Strehl values even with best-effort drops) and at least six view
        # periods (>= 5 PSFs and slope maps on a fast machine too), then the viewer stops
        lv = _StderrLines(v)
        lv.wait_for("aosim view: following")
        run_on(env, run_id, proc, 400, time.monotonic(), SIX_VIEW_PERIODS_S)
        v.send_signal(signal.SIGINT)
        rc = v.wait(GUARD_S)
        recorded_s = time.monotonic() - viewer_started  # the viewer's whole life, an upper bound
        lv.thread.join(GUARD_S)
        err = lv.text()
        print(err, file=sys.stderr)
        assert rc == 0, err
        assert stop_run(proc) == 130, _tail(out.parent / f"{run_id}.log")
    assert "malformed 0" in err and f"run {run_id}" in err

    from astropy.io import fits

    summary = json.loads((out / "summary.json").read_text())
    cal = summary["run"]["calibration_iterations"]
    assert cal > 0, "a fresh cache should make the run calibrate"
    with fits.open(out / "science_h.fits") as h:
        strehl_ts = np.asarray(h["STREHLTS"].data, dtype=np.float32)
        diffraction_peak = float(np.asarray(h["DIFFRACTION"].data, dtype=np.float64).max())
        n_psf = h["DIFFRACTION"].data.shape[0]

    ents = read_rrd(rrd)
    for e in (
        "/science/psf/h",
        "/science/strehl/h",
        "/wfs/spots",
        "/wfs/slopes",
        "/wfs/slopes_xy",
        "/wfs/slopes_rms",
        "/dm/surface",
        "/atmos/layers/0",
    ):
        assert e in ents, f"{e} missing from the .rrd (has {sorted(ents)})"

    # Strehl: each logged value equal to the run's own time series (float32 exactly), shifted by the
    # calibration iterations. View publishers are best effort (a viewer must never slow the run), so on
    # a saturated machine a whole view interval's batch may be dropped by the bus: require that almost every
    # iteration since the first one received arrived, not all of them.
    s = scalars(ents["/science/strehl/h"])
    its = sorted(s)
    assert len(its) > 200, f"only {len(its)} Strehl values logged"
    span = its[-1] - its[0] + 1
    assert len(its) >= 0.8 * span, f"only {len(its)} of {span} Strehl iterations arrived"
    loop = [k for k in its if k >= cal]
    assert len(loop) > 200
    assert loop[-1] - cal < len(strehl_ts)
    want = strehl_ts[np.array(loop) - cal]
    got = np.array([s[k] for k in loop], dtype=np.float64)
    assert np.array_equal(got.astype(np.float32), want), "logged Strehl differs from STREHLTS"
    assert np.array_equal(got, want.astype(np.float64)), "a Strehl value was altered on the way"

    # sim_time is the loop time
    rb = ents["/science/strehl/h"][0]
    k0 = rb.column("iteration")[0].as_py()
    t0 = rb.column("sim_time")[0].value / 1e9
    assert t0 == pytest.approx(max(k0 - cal, 0) * summary["run"]["dt_s"], abs=1e-9)

    # PSF: log10 of the instantaneous PSF (sum 1), whose peak over the diffraction peak is that
    # iteration's Strehl
    psfs = depth_images(ents["/science/psf/h"])
    assert len(psfs) >= 5
    for k, img in psfs:
        assert img.shape == (n_psf, n_psf)
        assert np.isfinite(img).all() and img.max() < 0.0
        lin = 10.0 ** img.astype(np.float64)
        assert lin.sum() == pytest.approx(1.0, rel=1e-3)
    # the Strehl batch holding a PSF's iteration goes out up to one view interval after the PSF (each
    # output keeps its own clock), so the viewer may stop between the two, or lose that batch (best
    # effort, as above): most PSFs must have their Strehl, and each one that has must match it
    loop_psfs = [(k, img) for k, img in psfs if k >= cal]
    matched = [(k, img) for k, img in loop_psfs if k in s]
    assert matched and len(matched) >= int(0.8 * len(loop_psfs)) - 1, (len(matched), len(loop_psfs))
    for k, img in matched:
        assert 10.0 ** float(img.max()) / diffraction_peak == pytest.approx(s[k], rel=1e-4)

    # images are decimated to <= image_hz (10 Hz) per entity over the time the viewer ran
    assert len(psfs) <= 10 * (recorded_s + 1.0) + 3, (len(psfs), recorded_s)
    layers = depth_images(ents["/atmos/layers/0"])
    assert layers and all(np.isfinite(img).all() for _, img in layers)

    # slopes: the x | y map holds, at the valid sub-apertures (row-major), the same values as the
    # arrows drawn there, up to one display scale; NaN elsewhere and in the column between x and y
    arrows = {
        k: np.asarray(v, dtype=np.float64)
        for rb in ents["/wfs/slopes"]
        if "Arrows2D:vectors" in rb.schema.names
        for k, v in zip(rb.column("iteration").to_pylist(), rb.column("Arrows2D:vectors").to_pylist())
        if v
    }
    origins = [
        v
        for rb in ents["/wfs/slopes"]
        if "Arrows2D:origins" in rb.schema.names
        for v in rb.column("Arrows2D:origins").to_pylist()
        if v
    ]
    assert origins, "no arrow origins (later rows take them latest-at from the first)"
    maps = dict(depth_images(ents["/wfs/slopes_xy"]))
    both = sorted(set(arrows) & set(maps))
    assert len(both) >= 5, (len(arrows), len(maps))
    scales = []
    for k in both:
        m, vec = maps[k].astype(np.float64), arrows[k]
        n = (m.shape[1] - 1) // 2
        assert m.shape[1] == 2 * n + 1 and np.isnan(m[:, n]).all()
        valid = np.isfinite(m[:, :n])
        assert (valid == np.isfinite(m[:, n + 1 :])).all() and int(valid.sum()) == len(vec)
        xy = np.stack([m[:, :n][valid], m[:, n + 1 :][valid]], axis=1)
        scale = float(np.sum(vec * xy) / np.sum(xy * xy))
        assert scale > 0 and np.allclose(vec, scale * xy, rtol=1e-5, atol=1e-6 * float(np.abs(vec).max()))
        # the origins in force: the centres of the valid sub-apertures, x = column
        rows, cols = np.nonzero(valid)
        assert np.array_equal(np.asarray(origins[-1], dtype=np.float64), np.stack([cols + 0.5, rows + 0.5], axis=1))
        scales.append(scale)
    assert max(scales) == pytest.approx(min(scales), rel=1e-6)  # one scale for the whole stream


# ------------------------------------------------------------------------------ 3. several at once
def test_two_viewers_at_once(env, tmp_path):
    out = tmp_path / "out"
    with live_run(env, out) as (run_id, proc):
        wait_loop_iterations(env, run_id, proc, 50)
        a = viewer_proc(env, run_id, "save", str(tmp_path / "a.rrd"), duration_s=GUARD_S)
        # the second through the CLI, following every output
        b = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "aosim.cli",
                "view",
                run_id,
                "--save",
                str(tmp_path / "b.rrd"),
                "--duration",
                str(GUARD_S),
                "--all-outputs",
                "--priority",
                "normal",
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # on observed progress, not a fixed recording time: both follow, then the run does 400
        # iterations more (each has > 100 Strehl values then, even with best-effort drops), then stop
        la, lb = _StderrLines(a), _StderrLines(b)
        la.wait_for("aosim view: following")
        lb.wait_for(f"aosim view: run {run_id}")  # all outputs: subscribed from the start, never narrows
        run_on(env, run_id, proc, 400, time.monotonic(), SIX_VIEW_PERIODS_S)  # >= 5 bar-chart batches
        for v in (a, b):
            v.send_signal(signal.SIGINT)
        ra, rb_ = a.wait(GUARD_S), b.wait(GUARD_S)
        la.thread.join(GUARD_S)
        lb.thread.join(GUARD_S)
        ea, eb = la.text(), lb.text()
        assert ra == 0 and rb_ == 0, ea + eb
        assert proc.poll() is None, "the run died while two viewers were attached"
        assert stop_run(proc) == 130
    ea_, eb_ = read_rrd(tmp_path / "a.rrd"), read_rrd(tmp_path / "b.rrd")

    # per-iteration vectors (DM state, commands) come in batches whose length varies: the default
    # viewer drops both from its subscription whatever the length of the first batch it saw, and
    # one that follows everything shows each as the latest state (a bar chart of one row), never as
    # an image of (rows, actuators)
    import re

    skipped = re.search(r"not following (.*) \(per-iteration", ea)
    assert skipped and set(skipped.group(1).split(", ")) == {"dm/state", "recon/commands"}, ea
    for ent in ("/dm/state", "/recon/commands"):
        assert ent in eb_, f"{ent} missing with all_outputs (has {sorted(eb_)})"
        assert not depth_images(eb_[ent]), f"{ent} logged as an image"
        bars = [
            v
            for rb in eb_[ent]
            if "BarChart:values" in rb.schema.names
            for v in rb.column("BarChart:values").to_pylist()
            if v
        ]
        shapes = {tuple(v[0]["shape"]) for v in bars}
        assert len(bars) >= 5 and shapes == {(241,)}, (len(bars), shapes)  # scao-8m: 241 valid actuators
    sa, sb = scalars(ea_["/science/strehl/h"]), scalars(eb_["/science/strehl/h"])
    assert len(sa) > 100 and len(sb) > 100
    common = sorted(set(sa) & set(sb))
    assert len(common) > 100, "the two viewers did not receive the same iterations"
    assert all(sa[k] == sb[k] for k in common)
    for ents in (ea_, eb_):
        assert depth_images(ents["/science/psf/h"]), "a viewer got no PSF"
        assert depth_images(ents["/wfs/spots"])


class _StderrLines:
    """Reads a process's stderr lines in a thread (so its pipe never fills); ``wait_for(marker)``."""

    def __init__(self, proc):
        import threading

        self.proc, self.lines, self.cond = proc, [], threading.Condition()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        for line in self.proc.stderr:
            with self.cond:
                self.lines.append(line)
                self.cond.notify_all()

    def wait_for(self, marker: str, timeout_s: float = GUARD_S) -> None:  # a hang guard
        with self.cond:
            ok = self.cond.wait_for(
                lambda: any(marker in line for line in self.lines) or self.proc.poll() is not None, timeout_s
            )
            assert ok and any(marker in line for line in self.lines), f"no {marker!r} from the viewer:\n{self.text()}"

    def text(self) -> str:
        return "".join(self.lines)


@pytest.mark.skipif(not hasattr(signal, "SIGUSR1"), reason="SIGUSR1/SIGUSR2 are POSIX only")
def test_paused_viewer_leaves_the_bus_and_resumes(env, tmp_path, monkeypatch):
    """SIGUSR1 pauses a viewer: nothing the run produces while it is paused reaches it, not even late
    (the run stops sending to it; no batch of the paused iterations arrives after it resumes), and
    SIGUSR2 resumes it into the same recording."""
    monkeypatch.setenv("AOSIM_RUNTIME_DIR", env["AOSIM_RUNTIME_DIR"])
    from aosim.control.client import connect

    rrd = tmp_path / "paused.rrd"
    with live_run(env, tmp_path / "out") as (run_id, proc), connect(run_id, timeout_s=REPLY_GUARD_S) as sim:

        def iteration() -> int:
            return max(s["iteration"] for s in sim.status())

        def advance(n: int) -> int:
            """Wait (on observed progress) until the run is ``n`` iterations further."""
            k0, deadline = iteration(), time.monotonic() + GUARD_S
            while (k := iteration()) < k0 + n:
                assert proc.poll() is None and time.monotonic() < deadline, "the run stopped moving"
                time.sleep(0.05)
            return k

        v = viewer_proc(env, run_id, "save", str(rrd), duration_s=60.0)
        lines = _StderrLines(v)
        lines.wait_for("aosim view: following")
        advance(200)  # the viewer records a while before it pauses
        v.send_signal(signal.SIGUSR1)
        lines.wait_for("aosim view: paused")
        # frames already on their way when the viewer left (the run looks up its subscribers every
        # 0.5 s and sends every bus.view_interval_s) have arrived by now: at least that long, and
        # the run has moved on (so its sender thread had the CPU too)
        time.sleep(1.0)
        advance(100)
        k_paused = iteration()
        k_resumed = advance(300)
        v.send_signal(signal.SIGUSR2)
        lines.wait_for("aosim view: resumed")
        advance(300)  # long enough for PSF frames after the pause (2 Hz) to come
        v.send_signal(signal.SIGINT)
        assert v.wait(HANG_GUARD_S) == 0, lines.text()
        lines.thread.join(10)
        assert proc.poll() is None, "the run died"
    assert k_resumed - k_paused > 100, (k_paused, k_resumed)
    got = read_rrd(rrd)
    strehl = sorted(scalars(got["/science/strehl/h"]))
    inside = [k for k in strehl if k_paused <= k <= k_resumed]
    assert not inside, f"{len(inside)} Strehl values of the paused iterations {k_paused}..{k_resumed} arrived"
    assert strehl[0] < k_paused and strehl[-1] > k_resumed, (strehl[0], strehl[-1], k_paused, k_resumed)
    # before and after the pause the series is (nearly: best-effort publishers, see above) complete
    for part in ([k for k in strehl if k < k_paused], [k for k in strehl if k > k_resumed]):
        assert len(part) >= 0.8 * (part[-1] - part[0] + 1), f"only {len(part)} of {part[-1] - part[0] + 1} iterations"
    psf = [k for k, _ in depth_images(got["/science/psf/h"])]
    assert any(k > k_resumed for k in psf) and not any(k_paused <= k <= k_resumed for k in psf), psf


def test_viewer_survives_malformed_frames(env, tmp_path):
    """Garbage on the view keys is counted and skipped; real frames keep being logged."""
    import zenoh

    from aosim.transport.bus import zenoh_config

    out = tmp_path / "out"
    with live_run(env, out) as (run_id, proc):
        info = _registered(env, run_id)
        # peers here do not route for others: the viewer connects to the junk publisher too
        junk_ep = f"tcp/127.0.0.1:{_free_port()}"
        from tests.transport.test_trust import junk_peer_trust

        s = zenoh.open(zenoh_config(listen=[junk_ep], connect=[], shm=False, trust=junk_peer_trust(info, tmp_path)))
        try:
            v = viewer_proc(
                env,
                run_id,
                "save",
                str(tmp_path / "m.rrd"),
                duration_s=GUARD_S,
                endpoints=info["endpoints"] + [junk_ep],
            )
            # on observed progress, not fixed times: once the viewer's subscription has reached the
            # junk peer (its publisher matches), ten rounds of junk go out; then the viewer is stopped
            pubs = {
                port: s.declare_publisher(f"aosim/{run_id}/view/{port}")
                for port in ("science/strehl", "wfs/spots", "bogus/port")
            }
            deadline = time.monotonic() + GUARD_S
            while not pubs["science/strehl"].matching_status.matching:
                assert v.poll() is None and time.monotonic() < deadline, "the viewer never subscribed"
                time.sleep(0.05)
            for _ in range(10):
                for junk in (b"", b"AOF1", b"AOF1\xff\xff\xff\xff", os.urandom(5000), b"x" * 100):
                    for pub in pubs.values():
                        pub.put(junk)
                    time.sleep(0.2)
            v.send_signal(signal.SIGINT)
        finally:
            s.close()
        rc, err = finish(v)
        assert rc == 0, err
    import re

    print(err, file=sys.stderr)
    n_bad = int(re.search(r"malformed (\d+)", err).group(1))
    assert n_bad > 0, err
    assert len(scalars(read_rrd(tmp_path / "m.rrd")["/science/strehl/h"])) > 100


def test_loopback_servers_and_taken_port(env, tmp_path):
    """serve-web binds 127.0.0.1 only; a taken gRPC port is refused up front (Rerun would only log)."""
    from aosim.errors import AosimError
    from aosim.viewer import rerun_bridge as rb

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    out = tmp_path / "out"
    try:
        with live_run(env, out) as (run_id, proc):
            v = viewer_proc(env, run_id, "serve-web", None, duration_s=5.0, grpc_port=port)
            rc, err = finish(v)
            assert rc != 0 and "taken" in err, err
            with pytest.raises(AosimError):
                rb.run_viewer("no-such-run-anywhere", "save", target=str(tmp_path / "x.rrd"))
    finally:
        busy.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux only")
def test_viewer_priority_reaches_every_thread():
    """``idle`` puts the process's existing threads and the ones it starts later (Zenoh's, Rerun's) in
    SCHED_IDLE; ``low`` adds 10 to the niceness; an unknown priority is refused by name; only the
    ``aosim view`` process changes its priority, never a caller of ``run_viewer`` (the test suite would
    otherwise run on at the lowest priority after the first in-process call)."""
    code = (
        "import os, threading\n"
        "from aosim.viewer.rerun_bridge import lower_priority\n"
        "early = []\n"
        "ev = threading.Event()\n"
        "t0 = threading.Thread(target=lambda: (ev.wait(), early.append(os.sched_getscheduler(0))))\n"
        "t0.start()\n"
        "n0 = os.nice(0)\n"
        "got = lower_priority({p!r})\n"
        "ev.set(); t0.join()\n"
        "late = []\n"
        "t1 = threading.Thread(target=lambda: late.append(os.sched_getscheduler(0))); t1.start(); t1.join()\n"
        "print(got, os.sched_getscheduler(0), early[0], late[0], os.nice(0) - n0)\n"
    )
    for priority, expect in (
        ("idle", f"idle {os.SCHED_IDLE} {os.SCHED_IDLE} {os.SCHED_IDLE} 0"),
        ("low", f"low {os.SCHED_OTHER} {os.SCHED_OTHER} {os.SCHED_OTHER} 10"),
        ("normal", f"normal {os.SCHED_OTHER} {os.SCHED_OTHER} {os.SCHED_OTHER} 0"),
    ):
        out = subprocess.run(
            [sys.executable, "-c", code.format(p=priority)], cwd=ROOT, capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 0, out.stderr
        assert out.stdout.split() == expect.split(), (priority, out.stdout)
    from aosim.errors import AosimError
    from aosim.viewer import rerun_bridge as rb

    before = (os.sched_getscheduler(0), os.nice(0))
    with pytest.raises(AosimError, match="priority 'urgent'"):
        rb.lower_priority("urgent")
    with pytest.raises(AosimError):  # the library call leaves its caller's priority alone
        rb.run_viewer("no-such-run-anywhere", "save", target="x.rrd")
    assert (os.sched_getscheduler(0), os.nice(0)) == before


# ------------------------------------------------------------------------------- 2. web in Chromium
class DevTools:
    """Just enough of the Chrome DevTools protocol over a standard-library websocket client."""

    def __init__(self, ws_url: str, timeout_s: float = 30.0):
        from urllib.parse import urlparse

        u = urlparse(ws_url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {u.path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        resp = b""
        while b"\r\n\r\n" not in resp:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the websocket handshake")
            resp += chunk
        head, self.buf = resp.split(b"\r\n\r\n", 1)
        if b" 101 " not in head.split(b"\r\n")[0]:
            raise ConnectionError(head.decode(errors="replace"))
        self.next_id = 0

    def _recv_exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools websocket closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _recv_message(self) -> str:
        parts = []
        while True:
            b0, b1 = self._recv_exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._recv_exact(8))[0]
            mask = self._recv_exact(4) if b1 & 0x80 else None
            data = self._recv_exact(n)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            op = b0 & 0x0F
            if op == 8:
                raise ConnectionError("DevTools closed the websocket")
            if op in (9, 10):  # ping/pong: ignore
                continue
            parts.append(data)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def call(self, method: str, **params):
        self.next_id += 1
        msg = json.dumps({"id": self.next_id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(msg)
        head = bytes([0x81]) + (
            bytes([0x80 | n])
            if n < 126
            else bytes([0x80 | 126]) + struct.pack(">H", n)
            if n < 65536
            else bytes([0x80 | 127]) + struct.pack(">Q", n)
        )
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(msg)))
        while True:
            reply = json.loads(self._recv_message())
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def close(self):
        self.sock.close()


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _listening_addresses(port: int) -> set[str]:
    out = subprocess.run(["ss", "-ltnH", f"sport = :{port}"], capture_output=True, text=True).stdout
    return {line.split()[3].rsplit(":", 1)[0] for line in out.splitlines() if line.strip()}


def _shows_psf(Image, png: bytes) -> bool:
    """The screenshot's PSF view has rendered (the same criteria the test asserts)."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    warm = (r > 180) & (g > 60) & (g < 200) & (b < 120)
    return img.std() > 10.0 and len(np.unique(img.reshape(-1, 3).astype(np.uint8), axis=0)) > 200 and warm.sum() > 50


def test_web_viewer_renders_in_headless_chromium(env, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        _skip("chromium is not installed (Debian: apt-get install -y chromium)")
    try:
        from PIL import Image
    except ImportError:
        Image = None
    out = tmp_path / "out"
    gport, wport, dport = _free_port(), _free_port(), _free_port()
    with live_run(env, out) as (run_id, proc):
        wait_loop_iterations(env, run_id, proc, 50)
        t_start = time.monotonic()
        # 2 images/s per entity: a software-rendered browser on a small machine keeps up with that
        v = viewer_proc(
            env, run_id, "serve-web", None, duration_s=GUARD_S, grpc_port=gport, web_port=wport, image_hz=2.0
        )
        browser = None
        try:
            deadline = time.monotonic() + GUARD_S  # hang guards: each wait ends on what it waits for
            while True:
                try:
                    with socket.create_connection(("127.0.0.1", wport), timeout=0.5):
                        break
                except OSError:
                    assert v.poll() is None, v.communicate()[1]
                    assert time.monotonic() < deadline, "the web viewer never listened"
                    time.sleep(0.2)
            # loopback only, both servers
            if shutil.which("ss"):
                for p in (gport, wport):
                    addrs = _listening_addresses(p)
                    assert addrs and addrs <= {"127.0.0.1"}, f"port {p} listens on {addrs}"
            from urllib.parse import quote

            url = f"http://127.0.0.1:{wport}/?url={quote(f'rerun+http://127.0.0.1:{gport}/proxy', safe='')}"
            profile = tempfile.mkdtemp(dir=tmp_path)
            browser = subprocess.Popen(
                [
                    chromium,
                    "--headless",
                    "--no-sandbox",
                    "--disable-gpu",
                    "--disable-background-networking",
                    "--disable-component-update",
                    "--disable-sync",
                    "--no-first-run",
                    "--enable-unsafe-swiftshader",
                    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
                    f"--user-data-dir={profile}",
                    f"--remote-debugging-port={dport}",
                    "--remote-allow-origins=*",
                    "--window-size=1280,800",
                    url,
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            ws = None
            deadline = time.monotonic() + GUARD_S
            while ws is None:
                try:
                    targets = json.loads(
                        urllib.request.urlopen(f"http://127.0.0.1:{dport}/json/list", timeout=2).read()
                    )
                    ws = next((t["webSocketDebuggerUrl"] for t in targets if t.get("type") == "page"), None)
                except OSError:
                    pass
                assert browser.poll() is None, "chromium exited"
                assert time.monotonic() < deadline, "no DevTools page target"
                if ws is None:
                    time.sleep(0.3)
            dev = DevTools(ws, timeout_s=GUARD_S)  # a software-rendered page on a loaded host is slow
            try:
                print(f"browser up after {time.monotonic() - t_start:.1f} s", file=sys.stderr)
                # the wasm app loads, connects and renders in its own time: screenshots until one
                # shows the PSF (observed), or after 25 s when Pillow cannot tell
                deadline = time.monotonic() + (GUARD_S if Image is not None else 25.0)
                while True:
                    time.sleep(5.0)  # each screenshot costs the software renderer too
                    png = base64.b64decode(dev.call("Page.captureScreenshot", format="png")["data"])
                    if (Image is not None and _shows_psf(Image, png)) or time.monotonic() > deadline:
                        break
                    assert v.poll() is None and proc.poll() is None, "the viewer or the run stopped"
                print(f"screenshot after {time.monotonic() - t_start:.1f} s", file=sys.stderr)
                title = dev.call("Runtime.evaluate", expression="document.title")["result"].get("value", "")
                html = dev.call(
                    "Runtime.evaluate", expression="document.body ? document.body.innerHTML.slice(0, 20000) : ''"
                )["result"].get("value", "")
            finally:
                dev.close()
            (tmp_path / "web.png").write_bytes(png)
            shot = Path(os.environ.get("AOSIM_VIEWER_SCREENSHOT", tmp_path / "web.png"))
            shot.write_bytes(png)
            assert v.poll() is None, "the viewer stopped early"
            assert proc.poll() is None, "the run stopped while the web viewer was attached"
        finally:
            if browser is not None:
                browser.terminate()
                try:
                    browser.wait(10)
                except subprocess.TimeoutExpired:
                    browser.kill()
                    browser.wait()
            if v.poll() is None:
                v.send_signal(signal.SIGINT)
            rc, err = finish(v, timeout=HANG_GUARD_S)
        print(err, file=sys.stderr)
        assert rc == 0, err
    assert "rerun" in (title + html).lower(), title
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    if Image is None:
        _skip("Pillow is not installed: the screenshot was taken but not analysed")
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    assert img.shape[0] >= 500 and img.shape[1] >= 800
    assert img.std() > 10.0, "the screenshot is (nearly) uniform"
    colours = np.unique(img.reshape(-1, 3).astype(np.uint8), axis=0)
    assert len(colours) > 200, f"only {len(colours)} colours: no image rendered"
    # the PSF view: the inferno colormap's bright yellow-white core and orange-red halo are present
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    warm = (r > 180) & (g > 60) & (g < 200) & (b < 120)
    assert warm.sum() > 50, "no inferno-coloured (PSF) pixels in the screenshot"
    assert "science/psf/h:" in err, err
