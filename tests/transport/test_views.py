"""View frames for live viewers (aosim.transport.views): batching, decimation and the sender thread,
through a real Zenoh bus (one peer publishes, a second peer subscribes like a viewer)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from aosim.transport import frames
from aosim.transport.bus import Bus, free_ports, zenoh_config
from aosim.stage import PortSpec
from aosim.transport.views import ViewBatch, ViewPublisher
from tests.helpers import HANG_GUARD_S

STEP = 2.0**-10  # s of the stand-in monotonic clock per iteration


def test_batch_grows_and_hands_over_rows_it_no_longer_touches():
    batch = ViewBatch((3,), "float32", capacity=2)
    for k in range(5):  # past two doublings
        batch.add(np.full(3, k, np.float32), k, 0.5 * k)
    rows, its, ts = batch.take()
    assert rows.shape == (5, 3) and its == [0, 1, 2, 3, 4] and ts == [0.0, 0.5, 1.0, 1.5, 2.0]
    np.testing.assert_array_equal(rows[:, 0], np.arange(5))
    for k in range(10, 15):  # the next batch must not write into the taken rows
        batch.add(np.full(3, k, np.float32), k, 0.0)
    np.testing.assert_array_equal(rows[:, 0], np.arange(5))
    assert batch.take()[1] == [10, 11, 12, 13, 14] and batch.n == 0


@pytest.fixture
def pair():
    """A publishing Bus and a second Zenoh peer connected to it, on a free loopback port."""
    port = free_ports(1)[0]
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = Bus("views-test", [endpoint], [], shm=False)
    peer = zenoh.open(zenoh_config(listen=[], connect=[endpoint], shm=False))
    yield bus, peer
    peer.close()
    bus.close()


def _collect(peer, run_id):
    got, lock = [], threading.Lock()

    def on_sample(sample):
        header, arr = frames.decode_frame(sample.payload.to_bytes())
        with lock:
            got.append((header, np.array(arr)))

    sub = peer.declare_subscriber(f"aosim/{run_id}/view/**", on_sample)
    return sub, got, lock


def _wait_matched(views, now_s):
    deadline = time.monotonic() + HANG_GUARD_S  # a guard: the wait follows observed delivery
    while time.monotonic() < deadline:
        views._checked = -1e18  # ask Zenoh again now
        views.refresh(now_s)
        if len(views._active) == 2:
            return
        time.sleep(0.05)
    raise AssertionError("the subscriber never matched the view publishers")


def _wait_for_what_zenoh_kept(bus, views, sent_before, got, lock):
    """After ``views.close()``: wait until everything Zenoh kept of the views has arrived.

    Views go out with congestion control DROP (a viewer never slows a run): on a loaded machine
    Zenoh may drop one, so waiting for a count of frames could wait forever. Instead the wait ends
    on a marker sent after close, reliably and at the views' priority (one queue: it arrives after
    everything Zenoh kept)."""
    deadline = time.monotonic() + HANG_GUARD_S  # closing hands the partial batches to Zenoh (its thread)
    while views.sent == sent_before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert views.sent > sent_before
    marker = bus.session.declare_publisher(
        "aosim/views-test/view/marker/end",
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        priority=zenoh.Priority.BACKGROUND,
    )
    end = np.zeros(1, np.float32)
    marker.put(frames.encode_frame(frames.make_header("views-test", "marker", "end", 0, 0.0, end), end))
    deadline = time.monotonic() + HANG_GUARD_S  # a guard: the wait follows observed delivery
    while time.monotonic() < deadline:
        with lock:
            if any(h.port == "end" for h, _ in got):
                break
        time.sleep(0.05)
    marker.undeclare()


def test_every_small_row_arrives_once_and_large_frames_are_decimated(pair):
    """2 000 iterations of a small output and a large one, with a stand-in monotonic clock advancing
    2^-10 s per iteration (exact in binary) and an interval of 100 such steps: the small one arrives as batches holding every iteration
    exactly once, in order; the large one as 20 frames (one per interval), each with the values of the
    iteration it was offered at although the stage overwrote its buffer right after (the sender
    thread works on a copy)."""
    bus, peer = pair
    specs = {
        ("wfs", "slopes"): PortSpec((4,), "float32", "rad", {"kind": "slopes", "valid": list(range(100))}),
        ("science", "psf"): PortSpec((64, 64), "float32", "", {"kind": "psf"}),
    }
    views = ViewPublisher(bus, "views-test", specs, interval_s=100 * STEP)
    sub, got, lock = _collect(peer, "views-test")
    _wait_matched(views, 0.0)
    small = np.zeros(4, np.float32)
    large = np.zeros((64, 64), np.float32)
    n = 2000
    for k in range(n):
        now = STEP * k  # periods of the view grid begin at multiples of the interval
        views.refresh(now)
        small[:] = k  # the stage reuses its buffers every iteration
        large[:] = k
        views.offer(("wfs", "slopes"), k, 0.002 * k, small, {}, now)
        views.offer(("science", "psf"), k, 0.002 * k, large, {}, now)
        small[:] = -1
        large[:] = -1
        # the clock here is synthetic: let the sender thread keep up (on a loaded machine its
        # bounded queue would otherwise drop frames, which is its job, but not this test's subject)
        while not views._queue.empty():
            time.sleep(0.001)
    assert views.dropped == 0
    sent = views.sent
    views.close()
    _wait_for_what_zenoh_kept(bus, views, sent, got, lock)
    sub.undeclare()
    with lock:
        slopes = [(h, a) for h, a in got if h.port == "slopes"]
        psfs = [(h, a) for h, a in got if h.port == "psf"]
    # every row that arrived arrived once, in order, with its own values and time; all of them
    # unless Zenoh dropped a frame (then only whole batches are missing, and most arrived)
    iterations = [i for h, _ in slopes for i in h.meta["batch_iterations"]]
    zenoh_dropped = views.sent - len(slopes) - len(psfs)
    if zenoh_dropped == 0:
        assert iterations == list(range(n))
        assert len(psfs) == 20
    else:
        assert iterations == sorted(set(iterations)) and len(iterations) >= 0.8 * n, zenoh_dropped
        assert len(psfs) >= 16, zenoh_dropped
    for h, a in slopes:
        ks = h.meta["batch_iterations"]
        assert ks == list(range(ks[0], ks[0] + len(ks)))  # a batch is consecutive iterations
        np.testing.assert_array_equal(a, np.repeat(np.asarray(ks, dtype=np.float32)[:, None], 4, axis=1))
        np.testing.assert_allclose(h.meta["batch_time_s"], 0.002 * np.asarray(ks))
    assert all(h.meta["kind"] == "slopes" and "valid" not in h.meta for h, _ in slopes)  # long lists stay off
    assert len({h.iteration for h, _ in psfs}) == len(psfs)
    for h, a in psfs:
        assert h.iteration % 100 == 0 and (a == h.iteration).all()
    assert views.failed == 0


def test_nothing_is_sent_or_kept_without_subscribers(pair):
    bus, _ = pair
    views = ViewPublisher(bus, "views-test", {("dm", "state"): PortSpec((3,), "float32")}, interval_s=0.1)
    for k in range(100):
        views.refresh(1e-3 * k)
        views.offer(("dm", "state"), k, 0.0, np.zeros(3, np.float32), {}, 1e-3 * k)
    assert views._batches == {} and views._sender is None
    views.close()


def test_frames_go_out_on_a_grid_every_process_shares(pair):
    """Two outputs whose iterations fall at different moments (as two processes' do) send their
    large frames and their batches in the same periods of the monotonic clock: at the first offer
    after each multiple of the interval, whatever moment each started at, so a viewer's host wakes
    for one burst per period rather than once per output."""
    bus, peer = pair
    interval = 64 * STEP
    spec = {
        ("a", "psf"): PortSpec((64, 64), "float32", "", {"kind": "psf"}),  # large: decimated
        ("b", "strehl"): PortSpec((1,), "float32", "", {"kind": "strehl"}),
    }
    views = ViewPublisher(bus, "views-test", spec, interval_s=interval)
    sub, got, lock = _collect(peer, "views-test")
    _wait_matched(views, 0.0)
    sent_at: dict[int, float] = {}
    img, value = np.zeros((64, 64), np.float32), np.zeros(1, np.float32)
    for k in range(640):
        now_a = 1.0 + 5 * STEP * k / 3  # output a: every 5/3 steps, from 1 s
        now_b = 1.0 + 7 * STEP + STEP * k  # output b: every step, 7 steps later
        views.refresh(now_a)
        sent_at[k] = now_a
        views.offer(("a", "psf"), k, 0.0, img, {}, now_a)
        views.offer(("b", "strehl"), k, 0.0, value, {}, now_b)
        # the clock here is synthetic: let the sender thread keep up (on a loaded machine its
        # bounded queue would otherwise drop frames, which is its job, but not this test's subject)
        while not views._queue.empty():
            time.sleep(0.001)
    assert views.dropped == 0
    sent = views.sent
    views.close()
    # the checks below hold for what arrived; a frame Zenoh dropped only thins the periods checked,
    # which have slack
    _wait_for_what_zenoh_kept(bus, views, sent, got, lock)
    sub.undeclare()
    with lock:
        psf_periods = [sent_at[h.iteration] // interval for h, _ in got if h.port == "psf"]
        batch_ends = [h.iteration for h, _ in got if h.port == "strehl"]
    # one large frame per period, each at the first iteration of a (since 1.0 s) in that period
    assert psf_periods == sorted(set(psf_periods)) and len(psf_periods) >= 16, psf_periods
    firsts = {}
    for k in range(640):
        firsts.setdefault(sent_at[k] // interval, k)
    assert all(firsts[p] == k for p, k in zip(psf_periods, (h.iteration for h, _ in got if h.port == "psf")))
    # b's batches go out at its first offer of each period (the very first offer sends at once, and
    # closing sends the rest)
    inner = batch_ends[1:-1]
    assert len(inner) >= 8 and batch_ends[0] == 0 and batch_ends[-1] <= 639
    for k in inner:
        # a batch goes out with the first offer of a new period, which is its last row
        assert (1.0 + 7 * STEP + STEP * k) // interval != (1.0 + 7 * STEP + STEP * (k - 1)) // interval
