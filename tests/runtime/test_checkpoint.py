"""Checkpoint and resume (``run.checkpoint_every``, ``aosim up --resume DIR``): a run killed with
SIGKILL (the single-process run, one worker of the default placement, or its launcher) and resumed
ends with PSFs (every FITS HDU) and summary figures bit-identical to an uninterrupted run; the
refusals (another manifest, other code, nothing complete) are one line and exit 2; and, in one
process without a bus, every shipped stage's state()/restore() continues a run bit for bit.

The runs are compose/scao-8m.toml made small (64 phase pixels, 8 × 8 sub-apertures, 9 × 9 DM) with
detector noise on, so the noise generators are checked as well as the screens, the integrator and
the long exposure; the interaction matrix is measured in every run (no cache: every run has the
same 33 calibration iterations), so a checkpoint may fall in the calibration or in the loop.
Every wait follows what is observed on disk or in /proc, with a generous overall guard; no sleep
stands for progress.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from aosim.compose.manifest import load_manifest
from aosim.compose.plan import compile_plan
from aosim.errors import AosimError
from aosim.runtime import checkpoint
from aosim.runtime.launcher import launch
from aosim.runtime.scheduler import ProcessRunner
from tests.helpers import COMPOSE, HANG_GUARD_S, ROOT, log_tail, run_cli, start_up
from tests.run_outputs import science_outputs


SCAO = COMPOSE / "scao-8m.toml"
SMALL = [
    "shared.pupil_pixels=64",
    "wfs.n_subaps=8",
    "dm.n_actuators=9",
    "recon.imat_cache=false",
    "recon.poke_spacing=4",
    "wfs.noise=true",
    "wfs.read_noise_e=2.0",
    "wfs.magnitude=11.0",
    "science.exposure_start=0",
]
CALIBRATION = 33  # 2 × 16 poke patterns + 1 with these settings (checked in the record)
LOOP = 300  # loop iterations of the killed runs: far more than what runs between a kill's two polls
EVERY = 25
GUARD_S = HANG_GUARD_S  # overall bound of every wait (a loaded machine), never a pace


def sets(overrides) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def up_options(iterations=LOOP, every=EVERY, extra=()):
    """The options of these tests' `aosim up` after the manifest and ``--out``."""
    return ["--iterations", iterations, "--quiet", *sets([*SMALL, f"run.checkpoint_every={every}"]), *extra]


def up_args(out, iterations=LOOP, every=EVERY, extra=()):
    return ["up", SCAO, "--out", out, *up_options(iterations, every, extra)]


def wait_for(condition, what: str, proc=None, guard_s: float = GUARD_S):
    """Poll ``condition()`` until true; fails if ``proc`` ends first or after ``guard_s``."""
    deadline = time.monotonic() + guard_s
    while time.monotonic() < deadline:
        got = condition()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run ended ({proc.returncode}) before {what}:\n{log_tail(proc)}")
        time.sleep(0.01)
    raise AssertionError(f"not within {guard_s:.0f} s: {what}")


def start(out: Path, extra=()) -> subprocess.Popen:
    """The run of ``up_args(out, extra=extra)`` in the background, its output in OUT.log beside OUT."""
    return start_up(SCAO, out, *up_options(extra=extra), log=out.parent / f"{out.name}.log")


def complete_loop_checkpoint(out: Path):
    """The newest complete checkpoint after the calibration (every process wrote its file), or None."""
    top = checkpoint.folder(out)
    if not top.is_dir():
        return None
    for d in sorted((d for d in top.iterdir() if d.name.isdigit()), reverse=True):
        if int(d.name) <= CALIBRATION:
            return None
        for js in d.glob("*.json"):
            try:
                procs = json.loads(js.read_text())["processes"]
            except (OSError, ValueError):
                break
            if all((d / f"{p}.json").exists() for p in procs):
                return int(d.name)
            break
    return None


def workers_of(out: Path, process: str | None = None) -> list[int]:
    """Pids of this run's worker processes (the launcher's config names its out dir), optionally one."""
    found = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            cmd = (p / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if "aosim.runtime.worker" in cmd and str(out) in cmd and (process is None or f'"process": "{process}"' in cmd):
            found.append(int(p.name))
    return found


def outputs(out: Path):
    """(science section, iterations done, every FITS HDU, the dms and recon sections) of a run."""
    sci, done, psfs = science_outputs(out)
    s = json.loads((out / "summary.json").read_text())
    return sci, done, psfs, s["dms"], s["recon"], s["run"]


def assert_same_outputs(ref: Path, got: Path):
    sci_a, done_a, psf_a, dms_a, rec_a, _ = outputs(ref)
    sci_b, done_b, psf_b, dms_b, rec_b, run_b = outputs(got)
    assert run_b["status"] == "completed" and done_b == done_a
    assert sci_b == sci_a  # every figure, exactly (JSON floats round-trip)
    assert dms_b == dms_a and rec_b == rec_a
    for name, hdus in psf_a.items():
        for i, (a, b) in enumerate(zip(hdus, psf_b[name], strict=True)):
            if a is None:
                assert b is None
            else:
                assert a.dtype == b.dtype and np.array_equal(a, b), f"{name} HDU {i} differs"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run (one process; the placement changes no bit: tests/runtime/test_placement_seeing.py)."""
    out = tmp_path_factory.mktemp("ref") / "run"
    run_cli(
        "up",
        SCAO,
        "--out",
        out,
        "--iterations",
        LOOP,
        "--quiet",
        "--single-process",
        *sets(SMALL),
        check=True,
        timeout=GUARD_S,
    )
    return out


def resume(out: Path, *extra):
    return run_cli("up", "--resume", out, "--quiet", *extra, timeout=GUARD_S)


# ------------------------------------------------------------------ killed and resumed
def test_single_process_killed_then_resumed_is_bit_identical(reference, tmp_path):
    out = tmp_path / "run"
    proc = start(out, extra=["--single-process"])
    k = wait_for(lambda: complete_loop_checkpoint(out), "a checkpoint in the loop", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "summary.json").exists()  # killed before the end: nothing was finished
    record = checkpoint.read_record(out)
    assert record["calibration"] == CALIBRATION
    r = resume(out, "--single-process")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["resumed_from_iteration"] >= k
    assert_same_outputs(reference, out)


def test_default_placement_worker_killed_then_resumed_is_bit_identical(reference, tmp_path):
    out = tmp_path / "run"
    proc = start(out)
    wait_for(lambda: complete_loop_checkpoint(out), "a checkpoint in the loop", proc)
    (pid,) = wait_for(lambda: workers_of(out, "wfs"), "the wfs worker")
    os.kill(pid, signal.SIGKILL)
    assert proc.wait(GUARD_S) == 1  # the launcher names the failure and ends the run
    assert "wfs" in log_tail(proc)
    wait_for(lambda: not workers_of(out), "every worker gone")
    r = resume(out)
    assert r.returncode == 0, r.stderr + r.stdout
    assert_same_outputs(reference, out)


@pytest.mark.slow
def test_default_placement_launcher_killed_then_resumed_is_bit_identical(reference, tmp_path):
    out = tmp_path / "run"
    proc = start(out)
    wait_for(lambda: complete_loop_checkpoint(out), "a checkpoint in the loop", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    try:  # the workers see their launcher gone and stop (or finish) by themselves
        wait_for(lambda: not workers_of(out), "the workers to end after their launcher")
    finally:
        for pid in workers_of(out):  # only if they did not: this test's own processes, by id
            os.kill(pid, signal.SIGKILL)
    r = resume(out)
    assert r.returncode == 0, r.stderr + r.stdout
    assert_same_outputs(reference, out)


# ------------------------------------------------------------------ refusals
@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
    """A short completed one-process run with checkpoints (copied before a test changes it)."""
    out = tmp_path_factory.mktemp("ck") / "run"
    run_cli(
        *up_args(out, iterations=10, every=20, extra=["--single-process", "--set", "science.shape_metrics=false"]),
        check=True,
        timeout=GUARD_S,
    )
    return out


def copy_of(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dst


def one_line_refusal(r, *words):
    assert r.returncode == 2, r.stderr + r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0], lines[0]


def relaunch(out: Path, overrides=None):
    """``aosim up [MANIFEST --set ...] --resume OUT --single-process`` in this process (no bus)."""
    return launch(
        None if overrides is None else SCAO,
        out,
        overrides=sets_plain(overrides),
        single_process=True,
        progress=False,
        attach=False,
        resume=True,
        log=lambda m: None,
    )


def sets_plain(overrides):
    return [] if overrides is None else list(overrides)


def test_resume_refuses_another_manifest(checkpointed, tmp_path):
    out = copy_of(checkpointed, tmp_path)
    same = [*SMALL, "run.checkpoint_every=20", "science.shape_metrics=false", "run.iterations=10"]
    # as a user meets it: one line, exit 2
    r = run_cli(
        "up", SCAO, "--resume", out, "--quiet", "--single-process", *sets([*same, "recon.gain=0.4"]), timeout=GUARD_S
    )
    one_line_refusal(r, "manifest differs")
    with pytest.raises(AosimError, match="manifest differs"):
        relaunch(out, [*same[:-1], "run.iterations=11"])
    with pytest.raises(AosimError, match="manifest differs"):  # the recorded manifest, extended by 1 iteration
        launch(None, out, iterations=11, single_process=True, progress=False, attach=False, resume=True)
    assert relaunch(out, same).status == "completed"  # the same manifest and --set values: accepted


def test_resume_refuses_other_code_and_nothing_complete(checkpointed, tmp_path):
    out = copy_of(checkpointed, tmp_path)
    rec = checkpoint.folder(out) / checkpoint.RECORD
    data = json.loads(rec.read_text())
    rec.write_text(json.dumps({**data, "code_key": "0" * 32}))
    with pytest.raises(AosimError, match="code differs"):
        relaunch(out)
    rec.write_text(json.dumps(data))
    # a checkpoint with a process's file missing is incomplete; none left: nothing to resume
    for d in checkpoint.folder(out).iterdir():
        if d.is_dir():
            for f in d.glob("*.json"):
                f.unlink()
    with pytest.raises(AosimError, match="no complete checkpoint"):
        relaunch(out)
    shutil.rmtree(checkpoint.folder(out))
    with pytest.raises(AosimError, match="no checkpoint record"):
        relaunch(out)


def test_a_fresh_run_clears_an_earlier_runs_checkpoints(checkpointed, tmp_path):
    out = copy_of(checkpointed, tmp_path)
    stale = checkpoint.iteration_dir(out, 999999)
    stale.mkdir()
    launch(
        SCAO,
        out,
        overrides=[*SMALL, "run.checkpoint_every=20"],
        iterations=2,
        single_process=True,
        progress=False,
        attach=False,
        log=lambda m: None,
    )
    assert not stale.exists() and checkpoint.read_record(out)["total_iterations"] == CALIBRATION + 2
    stale.mkdir(parents=True)
    launch(
        SCAO,
        out,
        overrides=[*SMALL],
        iterations=2,
        single_process=True,
        progress=False,
        attach=False,
        log=lambda m: None,
    )  # no checkpoints asked for: none left from before
    assert not checkpoint.folder(out).exists()


# ------------------------------------------------------------------ every stage, in one process
VARIANTS = {
    "mvm-fourier_ar": [],
    "stencil-screen": ["atmos.screen_method=stencil"],
    "sor": ["recon.method=sor"],
    "sparse_ls": ["recon.method=sparse_ls"],
    "ftr-delay": ["recon.method=ftr", "recon.delay_frames=2", "recon.leak=0.01"],
    "lgs": ["wfs.lgs_altitude_m=90000.0", "wfs.sodium_thickness_m=1000.0", "wfs.phase_oversampling=3"],
    "modal-dm-stroke": ["dm.kind=modal", "dm.n_modes=20", "dm.stroke_m=2e-7"],
    "two-layers-wind": [
        "atmos.layers=[{height_m=0.0, cn2_fraction=0.6, wind_speed_ms=7.0, wind_direction_deg=30.0},"
        "{height_m=5000.0, cn2_fraction=0.4, wind_speed_ms=15.0, wind_direction_deg=100.0}]",
        "atmos.field_radius_arcsec=2.0",
    ],
}


def _run_in_process(manifest, plan, out: Path, resume_at: int | None = None):
    runner = ProcessRunner(manifest, [s.name for s in manifest.services], "ck-test", out, log=lambda m: None, plan=plan)
    try:
        runner.setup()
        if resume_at is not None:
            checkpoint.restore_runner(runner, checkpoint.iteration_dir(out, resume_at), resume_at)
        results = runner.run()
        return runner, results
    finally:
        runner.close()


def _plain_state(stage):
    arrays: dict = {}
    tree = checkpoint.encode(stage.state(), arrays, "s")
    return tree, arrays


DEFAULT_VARIANTS = ("mvm-fourier_ar", "sor", "ftr-delay")  # the others: -m slow (2-20 s each on a loaded machine)


@pytest.mark.parametrize(
    "variant", [v if v in DEFAULT_VARIANTS else pytest.param(v, marks=pytest.mark.slow) for v in VARIANTS]
)
def test_every_stage_resumes_bit_identically_in_one_process(variant, tmp_path):
    # FWHM and EE at the end are functions of the long exposure, compared below array by array
    overrides = [
        *SMALL,
        *VARIANTS[variant],
        "run.iterations=12",
        "run.checkpoint_every=5",
        "science.shape_metrics=false",
    ]
    if variant == "lgs":
        overrides.remove("wfs.magnitude=11.0")
    manifest = load_manifest(SCAO, overrides)
    plan = compile_plan(manifest)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    a, res_a = _run_in_process(manifest, plan, whole)
    ks = sorted(int(d.name) for d in checkpoint.folder(whole).iterdir() if d.name.isdigit())
    assert ks, "no checkpoint written"
    for k in sorted({ks[0], ks[-1]}):  # the oldest and newest kept (in the calibration, in the loop)
        shutil.rmtree(cut, ignore_errors=True)
        shutil.copytree(whole, cut)
        b, res_b = _run_in_process(manifest, plan, cut, resume_at=k)
        for name in res_a:
            assert res_b[name]["sections"] == res_a[name]["sections"], (k, name)
        for name, stage in a.stages.items():  # and the state the two runs end with, array by array
            tree_a, arr_a = _plain_state(stage)
            tree_b, arr_b = _plain_state(b.stages[name])
            assert tree_a == tree_b, (k, name)
            for key in arr_a:
                assert arr_a[key].dtype == arr_b[key].dtype and np.array_equal(
                    arr_a[key], arr_b[key], equal_nan=True
                ), (k, name, key)


@pytest.mark.slow
def test_fpga_bridge_emulated_resumes_bit_identically(tmp_path):
    overrides = [
        *SMALL,
        "wfs.device=emulated",
        "run.iterations=8",
        "run.checkpoint_every=4",
        "science.shape_metrics=false",
    ]
    manifest = load_manifest(COMPOSE / "scao-8m-fpga.toml", overrides)
    plan = compile_plan(manifest)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    _, res_a = _run_in_process(manifest, plan, whole)
    k = max(int(d.name) for d in checkpoint.folder(whole).iterdir() if d.name.isdigit())
    shutil.copytree(whole, cut)
    _, res_b = _run_in_process(manifest, plan, cut, resume_at=k)
    for r in (res_a, res_b):  # the device process's name (its pid) differs from run to run
        r["wfs"]["sections"]["wfs_device"]["wfs"].pop("device")
    assert {n: r["sections"] for n, r in res_b.items()} == {n: r["sections"] for n, r in res_a.items()}
    assert res_b["wfs"]["sections"]["wfs_device"]["wfs"]["frames"] == plan.total_iterations


def test_state_trees_round_trip_through_the_files(tmp_path):
    rng = np.random.default_rng(3)
    tree = {
        "a": rng.standard_normal((3, 4)).astype(np.float32),
        "n": 5,
        "x": 0.1 + 1e-17,
        "none": None,
        "rng": rng.bit_generator.state,
        "list": [np.arange(3), {"deep": np.zeros(2, bool)}],
        "s": "text",
    }
    arrays: dict = {}
    doc = json.loads(json.dumps(checkpoint.encode(tree, arrays, "t")))
    np.savez(tmp_path / "a.npz", **arrays)
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        back = checkpoint.decode(doc, {k: z[k] for k in z.files})
    assert back["n"] == 5 and back["x"] == tree["x"] and back["none"] is None and back["s"] == "text"
    assert back["rng"] == tree["rng"]
    assert np.array_equal(back["a"], tree["a"]) and back["a"].dtype == np.float32
    assert np.array_equal(back["list"][0], np.arange(3)) and back["list"][1]["deep"].dtype == bool
    with pytest.raises(TypeError, match="object"):
        checkpoint.encode({"bad": object()}, {}, "t")


def test_a_stage_without_state_writes_no_checkpoint_and_says_so(tmp_path):
    manifest = load_manifest(ROOT / "tests" / "manifests" / "loop.toml", ["run.checkpoint_every=2", "run.iterations=6"])
    said = []
    runner = ProcessRunner(manifest, [s.name for s in manifest.services], "ck-none", tmp_path, log=said.append)
    try:
        runner.setup()
        runner.run()
    finally:
        runner.close()
    assert any("has no state()" in m for m in said)
    assert not checkpoint.folder(tmp_path).exists() or not any(
        d.is_dir() for d in checkpoint.folder(tmp_path).iterdir()
    )
