"""The run-wide status a launcher builds from stamp batches and hold states, and the batches'
merging into complete iterations (pure, no bus)."""

from __future__ import annotations

import pytest

from aosim.control.run_status import RunStatus
from aosim.runtime.stamps import Completion, StampBatch

PROCESSES = {"loop": ["wfs", "recon"], "science": ["science"]}


def test_iteration_is_the_next_one_a_process_starts():
    rs = RunStatus(PROCESSES, calibration=10, total=110)
    rs.started("loop", 0, 100.0)
    rs.started("science", 0, 100.5)
    rs.started("science", 5, 200.0)  # only the first report starts the clock
    last_k = {"loop": 39, "science": 40}
    loop, sci = rs.snapshot(["loop", "science"], last_k, now=101.0)
    assert (loop["process"], loop["services"], loop["iteration"], loop["loop_iteration"]) == (
        "loop",
        ["wfs", "recon"],
        40,
        30,
    )
    assert (sci["iteration"], sci["iterations"], sci["held"], sci["hold_at"]) == (41, 110, False, None)
    # rate from each process's first finished iteration: 39 more in 1 s, 40 more in 0.5 s
    assert loop["rate_hz"] == pytest.approx(39.0) and sci["rate_hz"] == pytest.approx(80.0)
    assert [s["process"] for s in rs.snapshot(["science"], last_k, now=101.0)] == ["science"]  # live ones only


def test_a_held_process_reports_its_hold_point_until_it_leaves_it():
    rs = RunStatus(PROCESSES, calibration=0, total=100)
    last_k = {"loop": 47, "science": 52}  # the last stamps of "loop" have not arrived yet
    rs.on_state({"process": "loop", "held": True, "hold_at": 50, "iteration": 50})
    rs.on_state({"process": "science", "held": False, "hold_at": 50, "iteration": 53})
    loop, sci = rs.snapshot(["loop", "science"], last_k, now=0.0)
    assert (loop["held"], loop["iteration"], loop["hold_at"]) == (True, 50, 50)
    assert (sci["held"], sci["iteration"], sci["hold_at"]) == (False, 53, 50)
    rs.on_state({"process": "loop", "held": False, "hold_at": None, "iteration": 50})
    last_k["loop"] = 60
    assert rs.snapshot(["loop"], last_k, now=0.0)[0]["iteration"] == 61


def test_malformed_or_foreign_states_are_ignored():
    rs = RunStatus(PROCESSES, calibration=0, total=10)
    for bad in (
        {},
        {"process": "nosuch", "held": True, "iteration": 3},
        {"process": "loop", "held": "yes", "iteration": 3},
        {"process": "loop", "held": True, "iteration": "3"},
    ):
        rs.on_state(bad)
    assert rs.snapshot(["loop"], {}, now=0.0)[0] == {
        "process": "loop",
        "services": ["wfs", "recon"],
        "iteration": 0,
        "loop_iteration": 0,
        "iterations": 10,
        "held": False,
        "hold_at": None,
        "rate_hz": 0.0,
    }


def test_batches_cover_every_iteration_once_and_flush_on_demand():
    sent = []
    batch = StampBatch("loop", sent.append, interval_s=3600.0)
    for _ in range(5):
        batch.finished()
    assert sent == []  # not yet due
    batch.flush()
    batch.flush()  # nothing new: nothing sent
    batch.finished()
    batch.flush()
    assert [(m["process"], m["k0"], len(m["t"])) for m in sent] == [("loop", 0, 5), ("loop", 5, 1)]
    every = StampBatch("loop", sent.append, interval_s=0.0)
    every.finished()
    assert sent[-1]["k0"] == 0 and len(sent[-1]["t"]) == 1  # due at once


def test_an_iteration_completes_when_every_process_has_finished_it_at_the_latest_time():
    c = Completion(["a", "b"], first_timed=2)
    c.add({"process": "a", "k0": 0, "t": [10.0, 11.0, 12.0, 13.0, 14.0]})
    assert c.done_through() == -1 and c.iteration_ms.count == 0  # b has finished nothing
    c.add({"process": "b", "k0": 0, "t": [10.5, 11.5, 12.0]})
    assert c.done_through() == 2
    assert (c.iteration_ms.count, c.iteration_ms.last) == (1, pytest.approx(500.0))  # 1 → 2: 11.5 s → 12.0 s
    c.add({"process": "b", "k0": 3, "t": [13.2, 14.6]})
    assert c.done_through() == 4 and c.iteration_ms.count == 3
    assert c.iteration_ms.mean == pytest.approx((500.0 + 1200.0 + 1400.0) / 3)
    assert c.iteration_ms.median == pytest.approx(1200.0, rel=2.5e-3)
    assert c.finished_at == {}  # nothing kept once complete
    assert c.add({"process": "zz", "k0": 0, "t": [1.0]}) is None and c.add({"k0": "x"}) is None
    assert c.add({"process": "a", "k0": 5, "t": ["x", None]}) == "a"  # malformed times: counted, not timed
    assert c.done_through() == 4 and c.iteration_ms.count == 3


def test_a_lost_batch_leaves_a_gap_not_a_double_interval():
    c = Completion(["a"])
    c.add({"process": "a", "k0": 0, "t": [0.0, 1.0]})
    c.add({"process": "a", "k0": 5, "t": [5.0, 6.0]})  # 2, 3, 4 were dropped
    assert c.done_through() == 6 and c.iteration_ms.count == 2 and c.iteration_ms.mean == pytest.approx(1000.0)


def test_a_batch_out_of_the_runs_bounds_is_refused_and_counted():
    """Values from the bus are bounded (#17 item 2): five stamps at k0 = 10**8 once froze the
    launcher completing 10**8 iterations; now such a batch is refused, counted, and changes nothing."""
    c = Completion(["a", "b"], total=100)
    c.add({"process": "a", "k0": 0, "t": [0.0, 1.0]})
    for p in ("a", "b"):
        assert c.add({"process": p, "k0": 10**8, "t": [1.0] * 5}) is None
    assert c.add({"process": "b", "k0": -3, "t": [1.0]}) is None
    assert c.add({"process": "b", "k0": 98, "t": [1.0, 2.0, 3.0]}) is None  # would end past 100
    assert c.rejected == 4 and c.last_k == {"a": 1} and c.done_through() == -1
    c.add({"process": "b", "k0": 0, "t": [0.5, 1.5]})
    assert c.done_through() == 1
