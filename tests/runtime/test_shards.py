"""One stage over several processes (``shards = N``): the manifest expansion, its errors, and runs that
are bit-identical to the unsharded one in one process, one process per member and across two network
namespaces (real processes, a real Zenoh bus).

The runs use compose/paper-scaling.toml made small (16 × 16 sub-apertures, 128 phase pixels, a 17 × 17
DM) with detector noise on in every WFS, so the noise streams are checked as well as the spots.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest


from aosim.compose.manifest import load_manifest
from aosim.errors import ManifestError
from aosim.optics.pupil import make_pupil
from aosim.optics.shack_hartmann import ShackHartmann
from aosim.optics.subapertures import row_shards, valid_subapertures
from tests import netns
from tests.run_outputs import science_outputs
from tests.helpers import COMPOSE, HANG_GUARD_S, MANIFESTS, ROOT, run_cli

PAPER = COMPOSE / "paper-scaling.toml"
SMALL = [
    "--set",
    "shared.pupil_pixels=128",
    "--set",
    "dm.n_actuators=17",
    "--set",
    "run.checkpoint_every=0",
    "--set",
    "science.exposure_start=0",
]
for _w in ("wfs1", "wfs2", "wfs3"):
    SMALL += [
        "--set",
        f"{_w}.n_subaps=16",
        "--set",
        f"{_w}.noise=true",
        "--set",
        f"{_w}.read_noise_e=2.0",
        "--set",
        f"{_w}.magnitude=11.0",
    ]
SHORT = ["--iterations", "8", *SMALL]


def small_overrides() -> list[str]:
    return [SMALL[i + 1] for i in range(0, len(SMALL), 2)]


# ------------------------------------------------------------------ the manifest expansion
def test_a_sharded_service_becomes_members_and_a_gather_with_the_whole_spec():
    whole = load_manifest(PAPER)
    m = load_manifest(PAPER, ["wfs1.shards=3", "wfs1.1.process=cpu2", "wfs1.process=recon"])
    names = [s.name for s in m.services]
    assert names[:5] == ["atmos", "wfs1.0", "wfs1.1", "wfs1.2", "wfs1"]
    assert m.service("wfs1.0").process == "wfs1.0" and m.service("wfs1.1").process == "cpu2"
    assert m.service("wfs1").process == "recon"
    assert all(m.service(f"wfs1.{i}").seed_name == "wfs1" for i in range(3))
    assert [str(e) for e in m.service("wfs1").inputs["slopes"]] == ["wfs1.0.slopes", "wfs1.1.slopes", "wfs1.2.slopes"]
    # consumers are unchanged and see exactly the unsharded spec (shape, dtype, units, metadata)
    a, b = whole.specs["wfs1"]["slopes"], m.specs["wfs1"]["slopes"]
    assert (a.shape, a.dtype, a.units) == (b.shape, b.dtype, b.units)
    assert a.meta.keys() == b.meta.keys()
    for key in a.meta:
        assert np.array_equal(a.meta[key], b.meta[key]), key
    assert [str(e) for e in m.service("recon").inputs["slopes"]] == ["wfs1.slopes", "wfs2.slopes", "wfs3.slopes"]
    parts = [m.specs[f"wfs1.{i}"]["slopes"].shape[0] for i in range(3)]
    assert sum(parts) == a.shape[0] and max(parts) - min(parts) < 0.15 * a.shape[0]
    # the viewer-only spot mosaic is published by each member (its rows), not gathered
    assert "spots" not in m.specs["wfs1"] and sum(m.specs[f"wfs1.{i}"]["spots"].shape[0] for i in range(3)) == 256


def test_placement_in_the_manifest_table(tmp_path):
    text = PAPER.read_text().replace(
        'name = "wfs2"\n', 'name = "wfs2"\nshards = 2\nshard.1 = { process = "b", host = "local" }\n'
    )
    p = tmp_path / "m.toml"
    p.write_text(text)
    m = load_manifest(p)
    assert (m.service("wfs2.0").process, m.service("wfs2.1").process) == ("wfs2.0", "b")
    assert load_manifest(p, ["wfs2.shards=1"]).service("wfs2").cls.__name__ == "ShackHartmannWFS"


@pytest.mark.parametrize(
    "overrides, key, expected",
    [
        (["recon.shards=2"], "services.recon.shards", "Reconstructor cannot be split"),
        (["wfs1.shards=33"], "services.wfs1.shards", "at most 32"),
        (["wfs1.shards=0"], "services.wfs1.shards", "from 1 to 1024"),
        (["wfs1.shards=two"], "services.wfs1.shards", "from 1 to 1024"),
        (["wfs1.shards=2", "wfs1.2.process=x"], "services.wfs1.shard.2", "index from 0 to 1"),
        (["wfs1.shards=2", "wfs1.1.host=elsewhere"], "services.wfs1.shard.1.host", "one of the hosts"),
        (["wfs1.shards=2", "wfs1.1.process=a b"], "services.wfs1.shard.1.process", "a process group name"),
    ],
)
def test_bad_shards_are_manifest_errors_naming_the_key(overrides, key, expected):
    with pytest.raises(ManifestError) as info:
        load_manifest(PAPER, overrides)
    assert info.value.key == key and expected in info.value.expected, str(info.value)
    assert str(PAPER) in str(info.value)


# ------------------------------------------------------------------ the physics, without a bus
@pytest.mark.parametrize(
    "n, S, P, u, centroider", [(128, 32, 8, 1, "cog"), (128, 32, 6, 2, "tcog"), (64, 16, 8, 1, "wcog")]
)
def test_a_band_of_rows_computes_its_slopes_and_noise_bit_for_bit(n, S, P, u, centroider):
    """Spots (batched FFT, GEMMs), centroids, reference and per-row noise of a band of rows equal
    the whole sensor's: no FFT plan or BLAS kernel chosen by the batch size changes a bit."""
    from aosim.optics.detector import Detector

    def sensor(rows):
        return ShackHartmann(
            make_pupil(n, 8.0, 0.1),
            8.0 / n,
            S,
            6e-7,
            0.25 * 4.848e-6,
            P,
            phase_oversampling=u,
            centroider=centroider,
            weights_fwhm_px=3.0,
            threshold=0.1,
            rows=rows,
        )

    def streams(s):
        return [np.random.default_rng([7, r]) for r, _, _ in s.row_blocks]

    full = sensor(None)
    opd = (np.random.default_rng(1).standard_normal((n, n)) * 2e-7).astype(np.float32)
    det = Detector(read_noise_e=1.0)
    whole = full.slopes_from_images(full.expose(full.spots(opd, flux=1e3), det, streams(full))).copy()
    B = full.n_valid
    lit = len(full.row_blocks)
    for count in sorted({2, 3, 5, lit}):
        for r0, r1 in row_shards(full.valid, count):
            part = sensor((r0, r1))
            got = part.slopes_from_images(part.expose(part.spots(opd, flux=1e3), det, streams(part)))
            sel = (full.valid_index[:, 0] >= r0) & (full.valid_index[:, 0] < r1)
            assert np.array_equal(np.concatenate([whole[:B][sel], whole[B:][sel]]), got), (count, r0, r1)
            assert np.array_equal(full.reference.reshape(2, -1)[:, sel].ravel(), part.reference)


@pytest.mark.parametrize("source_altitude_m", [np.inf, 90e3])
def test_the_opd_of_a_band_of_rows_is_that_of_the_whole_pupil(source_altitude_m):
    from aosim.optics.propagation import path_opd

    rng = np.random.default_rng(3)
    layers = [rng.standard_normal((150, 150)).astype(np.float32), rng.standard_normal((170, 170)).astype(np.float32)]
    args = (layers, [0.0, 5e3], [[0.25, 0.5], [0.75, 0.1]], 0.05, [2e-5, -1e-5], 128)
    whole = path_opd(*args, source_altitude_m=source_altitude_m)
    for a, b in ((0, 9), (31, 77), (120, 128)):
        band = path_opd(*args, source_altitude_m=source_altitude_m, rows=(a, b))
        assert np.array_equal(band[a:b], whole[a:b]) and not band[:a].any() and not band[b:].any()


def test_row_bands_cover_every_row_with_balanced_work():
    valid, _ = valid_subapertures(make_pupil(256, 8.0, 0.14), 32, 0.5)
    for count in (1, 2, 3, 4, 6, 7, 32):
        bands = row_shards(valid, count)
        assert bands[0][0] == 0 and bands[-1][1] == 32 and all(a[1] == b[0] for a, b in zip(bands, bands[1:]))
        work = [int(valid[a:b].sum()) for a, b in bands]
        assert min(work) > 0 and (count > 8 or max(work) - min(work) <= 2 * valid.sum(axis=1).max())
    with pytest.raises(ValueError):
        row_shards(valid, 33)


# ------------------------------------------------------------------ runs, bit-identical


def assert_same(a, b):
    sci_a, n_a, psf_a = a
    sci_b, n_b, psf_b = b
    assert n_a == n_b == 8
    assert sci_a == sci_b
    for name in psf_a:
        assert len(psf_a[name]) == len(psf_b[name])
        for x, y in zip(psf_a[name], psf_b[name]):
            assert x.dtype == y.dtype and np.array_equal(x, y), name


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One interaction-matrix cache for every run (the matrix is measured once, then shared)."""
    return {"AOSIM_CACHE": str(tmp_path_factory.mktemp("imat-cache"))}


@pytest.fixture(scope="module")
def unsharded(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("unsharded")
    run_cli(
        "up", PAPER, "--out", out, "--single-process", "--quiet", *SHORT, check=True, timeout=HANG_GUARD_S, env=cache
    )
    return science_outputs(out)


def test_sharded_in_one_process_is_identical(unsharded, tmp_path, cache):
    run_cli(
        "up",
        PAPER,
        "--out",
        tmp_path,
        "--single-process",
        "--quiet",
        *SHORT,
        "--set",
        "wfs1.shards=3",
        "--set",
        "wfs2.shards=2",
        "--set",
        "wfs3.shards=16",
        check=True,
        timeout=HANG_GUARD_S,
        env=cache,
    )
    assert_same(unsharded, science_outputs(tmp_path))


def test_sharded_one_process_per_member_is_identical(unsharded, tmp_path, cache):
    """wfs1 over four processes of its own, its gather with the reconstructor; wfs2's members
    grouped with other services; wfs3 whole."""
    run_cli(
        "up",
        PAPER,
        "--out",
        tmp_path,
        "--quiet",
        "--run-id",
        f"shards-mp-{os.getpid()}",
        *SHORT,
        "--set",
        "wfs1.shards=4",
        "--set",
        "wfs1.process=recon",
        "--set",
        "wfs2.shards=2",
        "--set",
        "wfs2.0.process=atmos",
        "--set",
        "wfs2.1.process=science",
        check=True,
        timeout=HANG_GUARD_S,
        env=cache,
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    placement = summary["run"]["placement"]
    assert all(f"wfs1.{i}@local: wfs1.{i}" in placement for i in range(4)), placement
    assert "recon@local: wfs1+recon" in placement and "atmos@local: atmos+wfs2.0" in placement, placement
    assert_same(unsharded, science_outputs(tmp_path))


@pytest.mark.netns
def test_shards_on_two_hosts_are_identical(unsharded, tmp_path, cache):
    """The members of wfs1 on two "hosts" (network namespaces over TCP, shared memory off), its
    gather on the first; both hosts' launchers given the run's credential (an authenticated bus)."""
    from aosim.transport.trust import Credential, save_credential

    why = netns.available()
    if why:
        pytest.skip(f"two-host test skipped: {why}")
    save_credential(tmp_path / "credential.json", Credential.new())
    with netns.two_hosts(subnet="10.213.78") as ((ns_a, addr_a), (ns_b, addr_b)):
        common = [
            "--credential",
            str(tmp_path / "credential.json"),
            "--set",
            f"hosts.a.address={addr_a}",
            "--set",
            f"hosts.b.address={addr_b}",
            "--set",
            "bus.port_base=7631",
            "--set",
            "bus.shm=false",
            "--run-id",
            f"shards-2h-{os.getpid()}",
            "--quiet",
            *SHORT,
            "--set",
            "wfs1.shards=3",
            "--set",
            "wfs1.1.host=b",
            "--set",
            "wfs1.2.host=b",
            "--set",
            "wfs1.2.process=wfs3",
            "--set",
            "wfs3.host=b",
            "--set",
            "science.host=b",
        ]
        for svc in ("atmos", "wfs1", "wfs2", "recon", "dm"):
            common += ["--set", f"{svc}.host=a"]
        netns.launch_on_hosts({"a": ns_a, "b": ns_b}, PAPER, tmp_path, common, ROOT, env=cache)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert "wfs1.0@a" in summary["run"]["placement"] and "wfs1.1@b" in summary["run"]["placement"]
    assert_same(unsharded, science_outputs(tmp_path / "a", tmp_path / "b"))


# ------------------------------------------------------------------ atmosphere by layers, science by targets
GLAO = MANIFESTS / "glao-2wfs.toml"
GLAO_SHORT = ["--iterations", "8", "--set", "science.exposure_start=0", "--set", "run.checkpoint_every=0"]


@pytest.fixture(scope="module")
def glao_unsharded(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("glao-unsharded")
    run_cli(
        "up",
        GLAO,
        "--out",
        out,
        "--single-process",
        "--quiet",
        *GLAO_SHORT,
        check=True,
        timeout=HANG_GUARD_S,
        env=cache,
    )
    return science_outputs(out)


@pytest.mark.parametrize("single", [True, False], ids=["one-process", "process-per-member"])
def test_atmosphere_by_layers_and_science_by_targets_are_identical(glao_unsharded, tmp_path, cache, single):
    """Two layers on two members, two targets on two members (each writing its own FITS and summary
    entry), and a WFS in two bands: the PSFs and the science summary are those of the whole run."""
    run_cli(
        "up",
        GLAO,
        "--out",
        tmp_path,
        "--quiet",
        *GLAO_SHORT,
        "--set",
        "atmos.shards=2",
        "--set",
        "science.shards=2",
        "--set",
        "wfs1.shards=2",
        *(["--single-process"] if single else ["--run-id", f"shards-glao-{os.getpid()}"]),
        check=True,
        timeout=HANG_GUARD_S,
        env=cache,
    )
    m = load_manifest(GLAO, ["atmos.shards=2", "science.shards=2"])
    assert [s.name for s in m.services if s.name.startswith(("atmos", "science"))] == [
        "atmos.0",
        "atmos.1",
        "atmos",
        "science.0",
        "science.1",
        "science",
    ]
    assert m.specs["atmos.0"]["layers"].meta["heights_m"] == [0.0]
    assert m.specs["science.1"]["psf"].meta["targets"] == ["off"]
    assert_same(glao_unsharded, science_outputs(tmp_path))
