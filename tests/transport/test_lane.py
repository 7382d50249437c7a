"""The zero-copy lane: views without copies, and a reused slot detected rather than misread."""

from __future__ import annotations

import os

import numpy as np
import pytest

from aosim.errors import FrameError, StaleSlotError
from aosim.transport import frames
from aosim.transport.lane import SHM_DIR, LaneReader, LaneWriter, remove_segments


@pytest.fixture
def lane():
    name = f"aosim-test-{os.getpid()}-lane"
    w = LaneWriter(name, 4096 * 4, slots=3)
    r = LaneReader(name, 4096 * 4, slots=3)
    yield w, r
    r.close()
    w.close()
    assert not os.path.exists(os.path.join(SHM_DIR, name))


def descriptor(w, k, arr):
    slot, seq, offset = w.write(arr)
    return frames.make_header(
        "t",
        "p",
        "x",
        k,
        0.0,
        arr,
        lane={"segment": w.name, "slot": slot, "seq": seq, "offset": offset, "nbytes": arr.nbytes},
    )


def test_view_is_zero_copy_and_read_only(lane):
    w, r = lane
    arr = np.arange(4096, dtype=np.float32)
    h = descriptor(w, 0, arr)
    view = r.view(h)
    assert np.array_equal(view, arr) and not view.flags.writeable
    assert view.ctypes.data % 64 == 0 and not view.flags.owndata


def test_reused_slot_is_detected(lane):
    w, r = lane
    first = descriptor(w, 0, np.full(4096, 1, np.float32))
    view = r.view(first)
    for k in range(1, 4):  # three more writes lap the 3-slot ring: slot 0 is reused
        descriptor(w, k, np.full(4096, k + 1, np.float32))
    with pytest.raises(StaleSlotError, match="reused the slot"):
        r.check(first.lane["slot"], first.lane["seq"])
    with pytest.raises(StaleSlotError):
        r.view(first)
    assert view[0] == 4.0  # what a reader without the check would have misread


def test_descriptors_are_validated_against_the_lane(lane):
    w, r = lane
    h = descriptor(w, 0, np.zeros(4096, np.float32))
    bad = [
        dict(h.lane, segment="aosim-elsewhere"),
        dict(h.lane, slot=7),
        dict(h.lane, offset=h.lane["offset"] + 64),
        dict(h.lane, seq=h.lane["seq"] + 1),
    ]
    for lane_fields in bad:
        hb = frames.make_header("t", "p", "x", 0, 0.0, (np.dtype("float32"), (4096,)), lane=lane_fields)
        with pytest.raises((FrameError, StaleSlotError)):
            r.view(hb)
    small = frames.make_header("t", "p", "x", 0, 0.0, (np.dtype("float32"), (16,)), lane=dict(h.lane, nbytes=64))
    with pytest.raises(FrameError, match="carries"):
        r.view(small)


def test_remove_segments_removes_only_the_named():
    keep = LaneWriter(f"aosim-keep-{os.getpid()}", 64, 2)
    gone = LaneWriter(f"aosim-gone-{os.getpid()}", 64, 2)
    try:
        assert remove_segments([gone.name, "aosim-never-existed"]) == 1
        assert os.path.exists(keep.path) and not os.path.exists(gone.path)
    finally:
        keep.close()
        gone.close()
