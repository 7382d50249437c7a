"""The compiled plan (aosim/compose/plan.py), the key scheme (aosim/transport/keys.py) and a run in
one process with no bus at all."""

from __future__ import annotations

import dataclasses
import json

import pytest

from aosim.compose.manifest import load_manifest
from aosim.compose.plan import Plan, compile_plan
from aosim.errors import ServiceFailed
from aosim.transport import keys
from tests.helpers import MANIFESTS

LOOP = MANIFESTS / "loop.toml"


def test_the_plan_of_a_manifest():
    m = load_manifest(LOOP)
    plan = compile_plan(m)
    assert list(plan.order) == m.order
    assert plan.calibration == 0 and plan.total_iterations == m.run.iterations == 50
    assert plan.specs["src"]["out"].shape == (4,)
    assert plan.consumers[("mix", "out")] == (("mix", "feedback", 1), ("sink", "x", 0))
    # one process per service: the 1 MiB frames take the zero-copy lane, the small ones Zenoh SHM
    assert dict(plan.channels[("big", "out")]) == {"lane": frozenset({"bigsink"})}
    assert dict(plan.channels[("src", "out")]) == {"shm": frozenset({"mix", "sink"})}
    assert plan.channel_for("big", "out", "bigsink") == "lane"
    info = plan.run_info("rt-loop-1")
    assert (info.run_id, info.seed, info.calibration_iterations, info.total_iterations) == ("rt-loop-1", 7, 0, 50)
    assert not hasattr(m, "calibration")  # the manifest is not changed by compiling it


def test_the_plan_cannot_be_changed():
    plan = compile_plan(load_manifest(LOOP), calibration=12)
    assert plan.calibration == 12
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.calibration = 0
    with pytest.raises(TypeError):
        plan.specs["src"] = {}
    with pytest.raises(TypeError):
        plan.specs["src"]["out"] = None
    with pytest.raises(TypeError):
        plan.channels[("big", "out")]["tcp"] = frozenset()


def test_the_plan_travels_to_another_process_unchanged():
    plan = compile_plan(load_manifest(LOOP), calibration=3)
    back = Plan.from_bytes(plan.to_bytes())
    for f in dataclasses.fields(Plan):
        a, b = getattr(plan, f.name), getattr(back, f.name)
        if f.name == "specs":
            a, b = {n: dict(p) for n, p in a.items()}, {n: dict(p) for n, p in b.items()}
        elif f.name == "channels":
            a, b = {k: dict(v) for k, v in a.items()}, {k: dict(v) for k, v in b.items()}
        elif f.name == "consumers":
            a, b = dict(a), dict(b)
        assert a == b, f.name
    with pytest.raises(ValueError):
        Plan.from_bytes(b"\x80\x05N.")  # pickled None: not a plan


def test_every_key_of_a_run_comes_from_one_scheme():
    assert keys.under("r-1", keys.data("wfs", "slopes")) == "aosim/r-1/data/wfs/slopes"
    assert keys.under("r-1", keys.ctl_run(keys.ANY)) == "aosim/r-1/ctl/_run/*"
    assert keys.relative_to("r-1", "aosim/r-1/ctl/_run/wfs", keys.ctl_prefix()) == keys.run_target("wfs")
    assert keys.ctl_status() == keys.ctl(keys.STATUS_TARGET)
    assert keys.ready_parts(keys.under("r", keys.ready("wfs", "abc123"))) == ("wfs", "abc123")
    assert keys.last_part(keys.under("r", keys.alive("recon"))) == "recon"
    assert keys.view("science", "psf").startswith(keys.view_prefix())


def test_one_process_runs_without_a_bus(tmp_path, monkeypatch):
    """``launch(single_process=True, attach=False)``: no Zenoh session is opened, nothing is
    registered, and the results are those of a single-process run with its bus."""
    import zenoh

    from aosim.runtime.launcher import launch

    with_bus = launch(LOOP, tmp_path / "bus", single_process=True, progress=False, run_id="rt-nobus-a")
    assert with_bus.status == "completed"

    def no_session(*args, **kwargs):
        raise AssertionError("a run with attach=False opened a Zenoh session")

    monkeypatch.setattr(zenoh, "open", no_session)
    alone = launch(LOOP, tmp_path / "alone", single_process=True, progress=False, run_id="rt-nobus-b", attach=False)
    assert alone.status == "completed", alone.error
    for name in ("sink", "bigsink"):
        a = json.loads((tmp_path / "bus" / f"sink_{name}.json").read_text())
        b = json.loads((tmp_path / "alone" / f"sink_{name}.json").read_text())
        assert a == b and b["count"] == 50
    assert alone.summary["sinks"] == with_bus.summary["sinks"]
    assert alone.summary["run"]["iterations_done"] == 50


def test_a_failing_stage_names_itself_in_process(tmp_path):
    from aosim.runtime.scheduler import ProcessRunner

    m = load_manifest(LOOP, ["src.fail_at=5"])
    runner = ProcessRunner(m, [s.name for s in m.services], "rt-fail-inproc", tmp_path, log=lambda *_: None)
    runner.setup()
    try:
        with pytest.raises(ServiceFailed) as err:
            runner.run()
    finally:
        runner.close()
    assert err.value.service == "src" and "service src failed at iteration 5" in str(err.value)


def test_one_process_sends_nothing_on_its_bus(tmp_path):
    """All stages in one process with a bus (for control and viewers): the manifest's process groups
    have channels between them, but no frame goes on the bus and no zero-copy lane is made."""
    import os

    from aosim.runtime.scheduler import ProcessRunner
    from aosim.transport.bus import Bus, free_ports
    from aosim.transport.lane import SHM_DIR, segment_name

    m = load_manifest(LOOP)
    assert compile_plan(m).channels  # one process per service in the manifest
    run_id = f"rt-onebus-{os.getpid()}"
    runner = ProcessRunner(m, [s.name for s in m.services], run_id, tmp_path, log=lambda *_: None)
    bus = Bus(run_id, [f"tcp/127.0.0.1:{free_ports(1)[0]}"], [], shm=False)
    try:
        runner.setup()
        runner.attach(bus, progress=False)
        assert runner.outbox.sends == frozenset()
        assert not os.path.exists(os.path.join(SHM_DIR, segment_name(run_id, "big", "out")))
        runner.run(iterations=3)
    finally:
        runner.close()
        bus.close()
