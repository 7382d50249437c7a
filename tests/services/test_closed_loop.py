"""Closed-loop SCAO against theory: fitting error, temporal error, reconstructors, cache, placement.

Runs go through the real launcher (all stages in this process, except the placement test which uses
one process per service on the bus). Residual variances are taken at the science wavelength from the
summary's residual_rms_nm (piston-removed, averaged over the long exposure).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from astropy.io import fits

from aosim.runtime.launcher import launch
from aosim.compose.manifest import load_manifest
from tests.helpers import COMPOSE, run_cli

SCAO = COMPOSE / "scao-8m.toml"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("imat-cache")


def run(tmp_path, cache, *overrides, iterations=300, exposure_start=100, tag="r"):
    out = tmp_path / tag
    res = launch(
        SCAO,
        out,
        overrides=[f"recon.cache_dir={cache}", f"science.exposure_start={exposure_start}", *overrides],
        iterations=iterations,
        single_process=True,
        progress=False,
    )
    assert res.status == "completed", res.error
    return res.summary


def residual_rad2(summary):
    h = summary["science"]["h"]
    return (2 * math.pi * h["residual_rms_nm"] * 1e-9 / h["wavelength_m"]) ** 2


def fitting_units(summary, r0_500=0.16, d=0.5):
    lam = summary["science"]["h"]["wavelength_m"]
    return (d / (r0_500 * (lam / 500e-9) ** 1.2)) ** (5 / 3)


def test_fitting_error_with_bright_star_and_slow_wind(tmp_path, cache):
    """Residual ≈ fitting error (+ the Shack-Hartmann's aliasing): a (d/r0)^(5/3) rad².

    Theory: a_F = 0.2–0.3 for a Fried DM with Gaussian influence functions (0.25 measured for this
    mirror by projection in tests/services/test_dm_physics.py); the sensor adds aliasing, ~0.05–0.1 (d/r0)^(5/3)
    for a Shack-Hartmann, so the total must lie in [0.2, 0.4]. At 0.5 m/s the screen moves 0.1 m in the
    exposure, so temporal error is negligible. Three independent seeds; the spread across them (≈ 5 %)
    is far inside the band, and the band is also checked to be ≥ 3 σ away from the mean.
    """
    coefs = []
    for seed in (1, 2, 3):
        s = run(tmp_path, cache, "atmos.layers.0.wind_speed_ms=0.5", f"run.seed={seed}", tag=f"s{seed}")
        coefs.append(residual_rad2(s) / fitting_units(s))
    mean, sem = float(np.mean(coefs)), float(np.std(coefs, ddof=1) / math.sqrt(len(coefs)))
    assert 0.2 <= mean <= 0.4, coefs
    assert min(mean - 0.2, 0.4 - mean) >= 3 * sem, (coefs, sem)


def test_temporal_error_grows_with_wind_and_delay(tmp_path, cache):
    """Servo-lag error σ² ∝ (v·τ)^(5/3): the residual grows with wind speed and with loop delay.

    With the same seed the fitting/aliasing part is common to all runs, so differences isolate the
    temporal term. Theory: (var(20 m/s) − var(0.5)) / (var(10) − var(0.5)) = (20^(5/3) − 0.5^(5/3)) /
    (10^(5/3) − 0.5^(5/3)) = 3.2; a single 0.8 s exposure samples the temporal error with ~30 % scatter
    (few independent wind crossings of a sub-aperture pattern), so the ratio must lie in [1.8, 5].
    """
    var = {
        w: residual_rad2(run(tmp_path, cache, f"atmos.layers.0.wind_speed_ms={w}", tag=f"w{w}"))
        for w in (0.5, 10.0, 20.0)
    }
    assert var[0.5] < var[10.0] < var[20.0], var
    ratio = (var[20.0] - var[0.5]) / (var[10.0] - var[0.5])
    assert 1.8 <= ratio <= 5.0, (ratio, var)
    delayed = [
        residual_rad2(
            run(
                tmp_path,
                cache,
                "atmos.layers.0.wind_speed_ms=10",
                f"recon.delay_frames={d}",
                "recon.gain=0.4",
                tag=f"d{d}",
            )
        )
        for d in (0, 1, 2)
    ]
    assert delayed[0] < delayed[1] < delayed[2], delayed


def test_sor_and_sparse_reach_the_matrix_strehl(tmp_path, cache):
    strehl = {
        m: run(tmp_path, cache, f"recon.method={m}", iterations=500, tag=m)["science"]["h"]["strehl"]
        for m in ("mvm", "sor", "sparse_ls")
    }
    assert strehl["mvm"] > 0.6, strehl
    assert abs(strehl["sor"] - strehl["mvm"]) <= 0.03, strehl
    assert abs(strehl["sparse_ls"] - strehl["mvm"]) <= 0.03, strehl


# 150 iterations of these take minutes on 2 cores (256² and 320² pupils, three or one 32–40² sensors):
# they run with -m slow; every other shipped manifest with a reconstructor runs by default
SLOW_MANIFESTS = {"paper-scaling.toml", "scao-20m-40x40.toml"}


def _manifests_with_a_reconstructor():
    """(path, reconstructor names) of every shipped manifest with a reconstructor, elt-* left out.

    The ELT manifests are left to bench/elt_bench.py: 150 iterations of them take minutes
    (elt-42m-scao) to hours (elt-42m) on this machine."""
    found = []
    for path in sorted(COMPOSE.glob("*.toml")):
        if path.name.startswith("elt-"):
            continue
        recons = [s.name for s in load_manifest(path).services if s.cls.__name__ == "Reconstructor"]
        if recons:
            found.append(
                pytest.param(
                    path, recons, id=path.stem, marks=[pytest.mark.slow] if path.name in SLOW_MANIFESTS else []
                )
            )
    return found


def test_the_slow_list_names_shipped_manifests():
    """A renamed manifest must not silently drop out of the closed-loop check."""
    assert SLOW_MANIFESTS <= {p.name for p in COMPOSE.glob("*.toml")}


@pytest.mark.parametrize("path, recons", _manifests_with_a_reconstructor())
def test_closing_the_loop_never_makes_strehl_worse(tmp_path, cache, path, recons):
    """Each shipped manifest with a reconstructor: closed loop ≥ open loop (gain ~0).

    GLAO (glao-*): the field-mean Strehl and each target's residual (see below)."""
    results = {}
    for label, gain in (("closed", None), ("open", 1e-6)):
        sets = [f"{r}.cache_dir={cache}" for r in recons]
        if gain is not None:
            sets += [f"{r}.gain={gain}" for r in recons]
        res = launch(
            path, tmp_path / f"{path.stem}-{label}", overrides=sets, iterations=150, single_process=True, progress=False
        )
        assert res.status == "completed", res.error
        results[label] = res.summary["science"]
    closed, open_ = results["closed"], results["open"]
    if path.name.startswith("glao-"):
        # partial correction over a wide field: 50 frames leave each target's peak a speckle (closed
        # f1 3.29 % < open 3.71 % once), so the figures are the field-mean Strehl and each target's
        # residual (a mean of the frames' variances, reduced wherever the ground layer is corrected)
        assert sum(c["strehl"] for c in closed.values()) >= sum(o["strehl"] for o in open_.values()), path.name
        for target in closed:
            assert closed[target]["residual_rms_nm"] < open_[target]["residual_rms_nm"], (path.name, target)
    else:
        for target in closed:
            assert closed[target]["strehl"] >= open_[target]["strehl"], (path.name, target)


def test_interaction_matrix_is_cached_and_reused(tmp_path, cache):
    first = run(tmp_path, cache, "recon.poke_amplitude=4e-8", iterations=50, exposure_start=0, tag="c1")
    second = run(tmp_path, cache, "recon.poke_amplitude=4e-8", iterations=50, exposure_start=0, tag="c2")
    assert first["run"]["calibration_iterations"] > 0
    assert second["run"]["calibration_iterations"] == 0
    assert second["recon"]["recon"]["interaction_matrix"] == "cache"
    assert first["science"] == second["science"]
    # anything that changes the response changes the key
    third = run(
        tmp_path,
        cache,
        "recon.poke_amplitude=4e-8",
        "wfs.pixel_scale_arcsec=0.3",
        iterations=5,
        exposure_start=0,
        tag="c3",
    )
    assert third["run"]["calibration_iterations"] > 0


def test_closed_loop_is_identical_in_one_process_per_service(tmp_path, cache):
    args = ["--iterations", "40", "--set", f"recon.cache_dir={cache}", "--set", "science.exposure_start=10", "--quiet"]
    run_cli("up", SCAO, "--out", tmp_path / "one", "--single-process", *args, check=True)
    run_cli("up", SCAO, "--out", tmp_path / "many", *args, check=True)
    a = json.loads((tmp_path / "one" / "summary.json").read_text())
    b = json.loads((tmp_path / "many" / "summary.json").read_text())
    assert a["science"] == b["science"]
    with fits.open(tmp_path / "one" / "science_h.fits") as x, fits.open(tmp_path / "many" / "science_h.fits") as y:
        assert np.array_equal(x[0].data, y[0].data)
