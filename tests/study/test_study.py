"""Studies (issue #16 items 3-4): `aosim sweep` (local pool, Dask, resumable, statistics) and `aosim plot`.

Runs of a tiny GLAO manifest (tests/manifests/glao-tiny.toml, 32 phase pixels, 20 iterations). No test
times anything: a sweep's runs finish when they finish."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from aosim.errors import ManifestError
from aosim.study.plots import plot
from aosim.study.sweep import parse_over, plan, split_values, sweep
from tests.helpers import HANG_GUARD_S, MANIFESTS, ROOT, run_cli


TINY = MANIFESTS / "glao-tiny.toml"
OVER = {"wfs.ring_radius_arcsec": [5.0, 20.0]}


def _sets(tmp_path):
    return [f"recon.cache_dir={tmp_path / 'cache'}"]


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """2 ring radii × 2 seeds of 20 iterations, two at a time through the CLI."""
    tmp = tmp_path_factory.mktemp("sweep")
    out = tmp / "sw"
    args = [
        "sweep",
        TINY,
        "--over",
        "wfs.ring_radius_arcsec=5.0,20.0",
        "--seeds",
        "2",
        "--jobs",
        "2",
        "--iterations",
        "20",
        "--out",
        out,
        "--set",
        f"recon.cache_dir={tmp / 'cache'}",
    ]
    first = run_cli(*args, timeout=HANG_GUARD_S, check=True)
    return tmp, out, args, first


def test_values_split_outside_brackets():
    assert split_values("1,2.5,[3, 4],'a,b'") == ["1", "2.5", "[3, 4]", "'a,b'"]
    assert parse_over(["a.b=1,[2,3]", "c.d=true"], "m") == {"a.b": [1, [2, 3]], "c.d": [True]}
    with pytest.raises(ManifestError, match="--over KEY=V1,V2"):
        parse_over(["nothing"], "m")


def test_seeds_are_the_slowest_order(tmp_path):
    """A sweep cut short leaves whole seeds: every point of seed 0 runs before any point of seed 1."""
    tasks = plan(TINY, {"wfs.ring_radius_arcsec": [5.0, 10.0, 20.0]}, 2, _sets(tmp_path), 20, tmp_path / "sw")
    assert [(t.seed_index, t.point) for t in tasks] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert len({t.key for t in tasks}) == 6


def test_a_bad_value_fails_before_any_run(tmp_path):
    with pytest.raises(ManifestError) as err:
        sweep(TINY, {"wfs.ring_radius_arcsec": [5.0, -3.0]}, 1, tmp_path / "sw", sets=_sets(tmp_path))
    assert err.value.key == "services.wfs.array.ring_radius_arcsec"
    assert not (tmp_path / "sw" / "runs").exists()


def test_sweep_runs_every_point_and_seed_with_mean_and_standard_error(swept):
    _, out, _, first = swept
    assert "4/4 runs completed" in first.stdout
    assert "[sweep] 4/4 runs done" in first.stderr and "ETA" in first.stderr
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["n_runs"] == 4 and doc["n_completed"] == 4
    runs = doc["runs"]
    assert sorted((r["values"]["wfs.ring_radius_arcsec"], r["seed"]) for r in runs) == [
        (5.0, 11),
        (5.0, 12),
        (20.0, 11),
        (20.0, 12),
    ]  # seeds run.seed + 0, 1 for every point
    for r in runs:
        s = json.loads((out / r["dir"] / "summary.json").read_text())
        assert s["run"]["seed"] == r["seed"] and s["run"]["iterations_done"] == 20
        assert r["summary"]["science"] == s["science"]
    # the two seeds differ, the two radii differ
    by = {(r["values"]["wfs.ring_radius_arcsec"], r["seed"]): r["summary"]["science"]["f0"]["strehl"] for r in runs}
    assert by[(5.0, 11)] != by[(5.0, 12)] and by[(5.0, 11)] != by[(20.0, 11)]
    for p in doc["points"]:
        radius = p["values"]["wfs.ring_radius_arcsec"]
        for name, t in p["science"].items():
            vals = [
                r["summary"]["science"][name]["strehl"] for r in runs if r["values"]["wfs.ring_radius_arcsec"] == radius
            ]
            assert t["strehl"]["values"] == vals
            assert t["strehl"]["mean"] == pytest.approx(np.mean(vals), rel=1e-12)
            assert t["strehl"]["sem"] == pytest.approx(np.std(vals, ddof=1) / math.sqrt(2), rel=1e-12)
    rows = (out / "sweep.csv").read_text().splitlines()
    assert rows[0].startswith("wfs.ring_radius_arcsec,target,x_arcsec,y_arcsec,field_angle_arcsec")
    assert len(rows) == 1 + 2 * 3  # points × targets
    head = rows[0].split(",")
    row = dict(zip(head, rows[1].split(",")))
    p0 = doc["points"][0]
    assert float(row["strehl_mean"]) == pytest.approx(p0["science"][row["target"]]["strehl"]["mean"], rel=1e-12)


def test_rerunning_the_command_skips_finished_runs(swept):
    _, out, args, _ = swept
    summaries = sorted(out.glob("runs/*/summary.json"))
    before = {p: p.stat().st_mtime_ns for p in summaries}
    doc_before = json.loads((out / "sweep.json").read_text())
    again = run_cli(*args, timeout=HANG_GUARD_S, check=True)
    assert "4/4 runs done (4 skipped, 0 failed)" in again.stderr
    assert {p: p.stat().st_mtime_ns for p in sorted(out.glob("runs/*/summary.json"))} == before
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["points"] == doc_before["points"]


def test_an_unfinished_run_is_run_again(swept, tmp_path):
    tmp, out, args, _ = swept
    import shutil

    copy = tmp_path / "sw"
    shutil.copytree(out, copy)
    victim = sorted(copy.glob("runs/*/summary.json"))[0]
    s = json.loads(victim.read_text())
    s["run"]["status"] = "stopped"  # as a Ctrl-C leaves it
    victim.write_text(json.dumps(s))
    again = run_cli(*[copy if a == out else a for a in args], timeout=HANG_GUARD_S, check=True)
    assert "4/4 runs done (3 skipped, 0 failed)" in again.stderr
    assert json.loads(victim.read_text())["run"]["status"] == "completed"


def test_an_interrupted_run_resumes_from_its_checkpoint_with_the_same_bits(tmp_path):
    # One run checkpointed every 10 iterations. Its copy is marked unfinished, as a kill leaves it,
    # twice: with its checkpoints (the re-run resumes at the newest) and without a complete one (it
    # runs from the start, and says why). Both end with the first run's bits.
    import shutil

    from astropy.io import fits

    args = ["sweep", TINY, "--seeds", "1", "--jobs", "1", "--set", "run.checkpoint_every=10"]
    args += ["--set", f"recon.cache_dir={tmp_path / 'cache'}"]
    run_cli(*args, "--out", tmp_path / "a", timeout=HANG_GUARD_S, check=True)
    (ref,) = (tmp_path / "a").glob("runs/*/")
    ref_summary = json.loads((ref / "summary.json").read_text())
    assert ref_summary["run"]["status"] == "completed" and "resumed_from_iteration" not in ref_summary["run"]
    newest = max(int(d.name) for d in (ref / "checkpoints").iterdir() if d.name.isdigit())
    assert newest >= 10
    for tag, resumed_at in (("b", newest), ("c", None)):
        shutil.copytree(tmp_path / "a", tmp_path / tag)
        (run,) = (tmp_path / tag).glob("runs/*/")
        s = json.loads((run / "summary.json").read_text())
        s["run"]["status"] = "interrupted"
        (run / "summary.json").write_text(json.dumps(s))
        for f in run.glob("science_*.fits"):
            f.unlink()  # the resumed (or repeated) run writes them again
        if resumed_at is None:
            for p in (run / "checkpoints").glob("0*/*.json"):
                p.unlink()  # no checkpoint is complete any more
        again = run_cli(*args, "--out", tmp_path / tag, timeout=HANG_GUARD_S, check=True)
        assert "1/1 runs done (0 skipped, 0 failed)" in again.stderr
        summary = json.loads((run / "summary.json").read_text())
        assert summary["run"]["status"] == "completed"
        assert summary["run"].get("resumed_from_iteration") == resumed_at
        log = (run / "log.txt").read_text()
        assert ("no complete checkpoint" in log and "running from the start" in log) == (resumed_at is None), log
        for f in sorted(ref.glob("science_*.fits")):
            with fits.open(f) as a, fits.open(run / f.name) as b:
                assert len(a) == len(b)
                for ha, hb in zip(a, b):
                    np.testing.assert_array_equal(ha.data, hb.data)
        for target, figures in ref_summary["science"].items():
            assert summary["science"][target]["strehl"] == figures["strehl"], target


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_signal_stops_the_sweep_and_starts_no_further_run(tmp_path, jobs):
    # One more point than jobs, runs far too long to finish: SIGINT to the sweep's process alone
    # (as `kill` or a batch scheduler sends it; a terminal's Ctrl-C reaches the pool's workers as
    # well) once every running run has written a checkpoint, i.e. is in its loop. The running runs
    # stop and keep their files, the last point never starts, and the exit status says "stopped".
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "sw"
    values = ",".join(["5.0", "10.0", "20.0"][: jobs + 1])
    cmd = [sys.executable, "-m", "aosim.cli", "sweep", str(TINY), "--over", f"wfs.ring_radius_arcsec={values}"]
    cmd += ["--seeds", "1", "--jobs", str(jobs), "--iterations", "100000000", "--out", str(out)]
    cmd += ["--set", "run.checkpoint_every=10", "--set", f"recon.cache_dir={tmp_path / 'cache'}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        guard = time.monotonic() + HANG_GUARD_S
        while len(list(out.glob("runs/*/checkpoints/0*/*.json"))) < jobs:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < guard, "the runs never reached a checkpoint"
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        while proc.poll() is None:  # until it exits, or a run starts after the stop
            assert len(list(out.glob("runs/*/"))) == jobs, "a run started after the stop"
            assert time.monotonic() < guard, "the sweep did not stop"
            time.sleep(0.2)
        _, err = proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "sweep stopped: the same command continues it" in err
    runs = sorted(out.glob("runs/*/"))
    assert len(runs) == jobs, "a run started after the stop"
    for run in runs:
        summary = json.loads((run / "summary.json").read_text())
        assert summary["run"]["status"] == "stopped"
        assert summary["run"]["iterations_done"] < 100000000  # stopped, not finished
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["stopped"] is True
    assert sorted(r["status"] for r in doc["runs"]) == ["not run"] + ["stopped"] * jobs


def test_dask_cluster_gives_the_same_runs(swept, tmp_path):
    distributed = pytest.importorskip("distributed", reason="Dask distributed is the optional extra aosim[dask]")
    tmp, out, _, _ = swept
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        doc = sweep(
            TINY,
            {"wfs.ring_radius_arcsec": [5.0]},
            2,
            tmp_path / "dask",
            sets=[f"recon.cache_dir={tmp / 'cache'}"],
            iterations=20,
            scheduler=c.scheduler_address,
            progress=False,
        )
    local = json.loads((out / "sweep.json").read_text())
    assert doc["n_completed"] == 2
    ref = {r["seed"]: r["summary"]["science"] for r in local["runs"] if r["values"]["wfs.ring_radius_arcsec"] == 5.0}
    for r in doc["runs"]:
        assert r["summary"]["science"] == ref[r["seed"]]  # same seed, same bits, wherever it ran


def _rgb_at(img, x, y, r=1):
    """RGB colours in the (2r+1)² pixels around (x, y) (pixels from the top-left)."""
    xi, yi = int(round(x)), int(round(y))
    return img[yi - r : yi + r + 1, xi - r : xi + r + 1, :3].reshape(-1, 3)


def _marker_shows(img, px, colours, tol=0.08):
    """Whether the pixels at a marker centre show one of ``colours`` (the curve's, or one drawn over it)."""
    return any(np.min(np.abs(_rgb_at(img, *px) - np.asarray(c)).max(axis=1)) < tol for c in colours)


def _check_curves(png, img_doc, expected_curves):
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[:2] == (img_doc["height"], img_doc["width"])
    curves = [c for ax in img_doc["axes"] for c in ax["curves"]]
    assert len(curves) == len(expected_curves)
    for c, (label, y) in zip(curves, expected_curves):
        assert c["label"] == label
        assert c["y"] == pytest.approx(y, rel=1e-9)
        for px in c["pixels"]:
            near = [o["color"] for o in curves for q in o["pixels"] if math.dist(q, px) < 5]
            assert _marker_shows(img, px, near), (label, px)
    return img


def test_plot_sweep_draws_the_sweep_numbers(swept, tmp_path):
    _, out, _, _ = swept
    written = plot(out, tmp_path)
    assert [p.name for p in written] == ["sweep_strehl.png", "sweep_fwhm.png"]
    doc = json.loads((out / "sweep.json").read_text())
    for png, key, scale in ((written[0], "strehl", 100.0), (written[1], "fwhm_arcsec", 1.0)):
        side = json.loads(png.with_suffix(".json").read_text())
        assert (side["width"], side["height"]) == (800, 500)
        ax = side["axes"][0]
        assert ax["xlabel"] == "field angle from the axis (arcsec)"
        assert ax["ylabel"] == ("long-exposure Strehl ratio (%)" if key == "strehl" else "FWHM (arcsec)")
        expected = []
        for p in doc["points"]:
            ts = sorted(p["science"].values(), key=lambda t: t["field_angle_arcsec"])
            expected.append(
                (f"ring_radius_arcsec = {p['values']['wfs.ring_radius_arcsec']}", [t[key]["mean"] * scale for t in ts])
            )
            curve = ax["curves"][len(expected) - 1]
            assert curve["x"] == [t["field_angle_arcsec"] for t in ts]
            assert curve["yerr"] == pytest.approx([t[key]["sem"] * scale for t in ts], rel=1e-9)
        _check_curves(png, side, expected)


def test_plot_of_a_sweep_cut_short_says_the_seeds_each_point_has(swept, tmp_path):
    # one run of the second point missing, as a stopped sweep leaves it: the title gives the range
    # of seeds, each curve its own n, and the legend keeps the sweep's order
    _, out, _, _ = swept
    doc = json.loads((out / "sweep.json").read_text())
    point = doc["points"][1]["point"]
    runs = [r for r in doc["runs"] if not (r["point"] == point and r["seed_index"] == 1)]
    doc["points"][1]["n_seeds"] = 1
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "sweep.json").write_text(json.dumps({**doc, "runs": runs}))
    written = plot(tmp_path / "cut", tmp_path / "png")
    ax = json.loads(written[0].with_suffix(".json").read_text())["axes"][0]
    assert ax["title"].endswith("mean ± s.e.m. of 1-2 seed(s)"), ax["title"]
    assert [c["label"] for c in ax["curves"]] == [
        "ring_radius_arcsec = 5.0 (n = 2)",
        "ring_radius_arcsec = 20.0 (n = 1)",
    ]
    full = json.loads(plot(out, tmp_path / "full")[0].with_suffix(".json").read_text())["axes"][0]
    assert full["title"].endswith("of 2 seed(s)") and "(n = " not in full["curves"][0]["label"]


def test_plot_run_shows_psfs_strehl_series_and_field_figures(swept, tmp_path):
    _, out, _, _ = swept
    run_dir = sorted(out.glob("runs/*"))[0]
    proc = run_cli("plot", run_dir, "--out", tmp_path, check=True)
    names = [line.rsplit("/", 1)[-1] for line in proc.stdout.split()]
    assert names == ["psf.png", "strehl_vs_iteration.png", "field.png"]
    summary = json.loads((run_dir / "summary.json").read_text())
    sci = sorted(summary["science"].values(), key=lambda t: math.hypot(*t["position_arcsec"]))
    side = json.loads((tmp_path / "field.json").read_text())
    assert [a["ylabel"] for a in side["axes"]] == [
        "long-exposure Strehl (%)",
        "FWHM (arcsec)",
        "encircled-energy radius (arcsec)",
    ]
    _check_curves(
        tmp_path / "field.png",
        side,
        [
            ("Strehl", [t["strehl"] * 100 for t in sci]),
            ("FWHM", [t["fwhm_arcsec"] for t in sci]),
            ("EE50 radius", [t["ee50_arcsec"] for t in sci]),
            ("EE80 radius", [t["ee80_arcsec"] for t in sci]),
        ],
    )
    # the PSF panels: one per target, labelled in arcsec, not an empty frame
    import matplotlib.image

    side = json.loads((tmp_path / "psf.json").read_text())
    assert [a["title"].split(" at ")[0] for a in side["axes"]] == ["f0", "f1", "f2"]
    assert all(a["xlabel"] == "x (arcsec)" for a in side["axes"])
    img = matplotlib.image.imread(tmp_path / "psf.png")
    assert img.shape[:2] == (side["height"], side["width"]) and img[..., :3].std() > 0.1
    series = json.loads((tmp_path / "strehl_vs_iteration.json").read_text())["axes"][0]
    assert series["xlabel"] == "loop iteration" and [c["n"] for c in series["curves"]] == [20, 20, 20]
