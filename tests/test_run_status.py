"""The run-wide status a launcher builds from progress reports and hold states (pure, no bus)."""

from __future__ import annotations

from aosim.runtime.run_status import RunStatus

PROCESSES = {"loop": ["wfs", "recon"], "science": ["science"]}


def test_iteration_is_the_next_one_every_service_of_the_process_starts():
    rs = RunStatus(PROCESSES, calibration=10, total=110)
    rs.on_progress("wfs", 0, now=100.0)
    rs.on_progress("science", 0, now=100.5)
    progress = {"wfs": 41, "recon": 39, "science": 40}
    loop, sci = rs.snapshot(["loop", "science"], progress, now=101.0)
    assert (loop["process"], loop["services"], loop["iteration"], loop["loop_iteration"]) == ("loop", ["wfs", "recon"], 40, 30)
    assert (sci["iteration"], sci["iterations"], sci["held"], sci["hold_at"]) == (41, 110, False, None)
    # rate from each process's first report: (40 - 1) iterations in 1 s, (41 - 1) in 0.5 s
    assert abs(loop["rate_hz"] - 39.0) < 1e-9 and abs(sci["rate_hz"] - 80.0) < 1e-9
    assert rs.snapshot(["science"], progress, now=101.0)[0]["process"] == "science"   # live ones only


def test_a_held_process_reports_its_hold_point_until_it_leaves_it():
    rs = RunStatus(PROCESSES, calibration=0, total=100)
    progress = {"wfs": 49, "recon": 49, "science": 52}
    rs.on_state({"process": "loop", "held": True, "hold_at": 50, "iteration": 50})
    rs.on_state({"process": "science", "held": False, "hold_at": 50, "iteration": 53})  # runs up, then holds
    loop, sci = rs.snapshot(["loop", "science"], progress, now=0.0)
    assert (loop["held"], loop["iteration"], loop["hold_at"]) == (True, 50, 50)
    assert (sci["held"], sci["iteration"], sci["hold_at"]) == (False, 53, 50)
    rs.on_state({"process": "loop", "held": False, "hold_at": None, "iteration": 50})
    progress["wfs"] = progress["recon"] = 60
    assert rs.snapshot(["loop"], progress, now=0.0)[0]["iteration"] == 61


def test_malformed_or_foreign_states_are_ignored():
    rs = RunStatus(PROCESSES, calibration=0, total=10)
    for bad in ({}, {"process": "nosuch", "held": True, "iteration": 3}, {"process": "loop", "held": "yes", "iteration": 3},
                {"process": "loop", "held": True, "iteration": "3"}):
        rs.on_state(bad)
    assert rs.snapshot(["loop"], {}, now=0.0)[0] == {"process": "loop", "services": ["wfs", "recon"], "iteration": 0,
                                                     "loop_iteration": 0, "iterations": 10, "held": False,
                                                     "hold_at": None, "rate_hz": 0.0}
