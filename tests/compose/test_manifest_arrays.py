"""Arrays in manifests (issue #16 item 1): service arrays, target layouts, enabled = false, --expanded."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from astropy.io import fits

from aosim.compose.manifest import load_manifest
from aosim.errors import ManifestError
from aosim.runtime.launcher import launch
from tests.helpers import COMPOSE, MANIFESTS, run_cli

GLAO = COMPOSE / "glao-8m.toml"


def _positions(manifest, prefix):
    return {s.name: tuple(s.params.position_arcsec) for s in manifest.services if s.name.startswith(prefix)}


def test_ring_array_expands_to_named_members_wired_as_a_list():
    m = load_manifest(GLAO)
    pos = _positions(m, "lgs.")
    assert list(pos) == [f"lgs.{i}" for i in range(5)]
    assert m.arrays == {"lgs": list(pos)}
    # on the ring: radius 250", azimuths 90° + 72° i (start_azimuth_deg = 90)
    for i, (x, y) in enumerate(pos.values()):
        assert math.hypot(x, y) == pytest.approx(250.0, abs=1e-6)
        assert math.degrees(math.atan2(y, x)) % 360 == pytest.approx((90 + 72 * i) % 360, abs=1e-6)
    recon = m.service("recon")
    assert [str(e) for e in recon.inputs["slopes"]] == [f"lgs.{i}.slopes" for i in range(5)]
    # glao-8m places the whole array, with the rest of the loop, in one process; the camera in another
    assert m.processes == {"loop": ["atmos", *pos, "recon", "dm"], "science": ["science"]}
    assert all(s.params.lgs_altitude_m == 90e3 for s in m.services if s.name in pos)  # shared table


def test_array_members_are_a_process_each_unless_the_array_names_one():
    # without `process`, each member is its own process (one process per service); with it, all the
    # members are in that process (a process group, as for any service), and `--set` moves them all
    m = load_manifest(MANIFESTS / "glao-2wfs-array.toml")
    assert m.processes["wfs.0"] == ["wfs.0"] and m.processes["wfs.1"] == ["wfs.1"]
    m = load_manifest(MANIFESTS / "glao-2wfs-array.toml", ["wfs.process=sensors", "recon.process=sensors"])
    assert m.processes["sensors"] == ["wfs.0", "wfs.1", "recon"]
    assert load_manifest(GLAO, ["lgs.process=wfs"]).processes["wfs"] == [f"lgs.{i}" for i in range(5)]


def test_one_override_moves_every_member():
    m = load_manifest(GLAO, ["lgs.ring_radius_arcsec=700", "lgs.array.count=3"])
    pos = _positions(m, "lgs.")
    assert list(pos) == ["lgs.0", "lgs.1", "lgs.2"]
    assert all(math.hypot(x, y) == pytest.approx(700.0, abs=1e-6) for x, y in pos.values())
    assert len(m.service("recon").inputs["slopes"]) == 3
    assert load_manifest(GLAO, ["lgs.noise=true"]).service("lgs.4").params.noise is True  # a parameter: all


def test_science_targets_from_line_grid_and_list():
    m = load_manifest(GLAO)
    targets = m.service("science").params.targets
    assert [t.name for t in targets] == [f"f{i}" for i in range(10)]
    assert [t.position_arcsec for t in targets] == [[150.0 * i, 0.0] for i in range(10)]
    assert all(t.wavelength_m == 1.25e-6 for t in targets)
    m = load_manifest(
        GLAO,
        [
            'science.targets=[{name = "g", wavelength_m = 1.25e-6, array = '
            '{layout = "grid", grid_shape = [3, 2], grid_spacing_arcsec = 100}}, '
            '{name = "p", wavelength_m = 2.2e-6, array = {layout = "list", '
            'positions_arcsec = [[1, 2], [3, 4]]}}, {name = "on", wavelength_m = 1.65e-6}]'
        ],
    )
    targets = m.service("science").params.targets
    assert [t.name for t in targets] == ["g0", "g1", "g2", "g3", "g4", "g5", "p0", "p1", "on"]
    assert [t.position_arcsec for t in targets[:6]] == [
        [-100.0, -50.0],
        [0.0, -50.0],
        [100.0, -50.0],
        [-100.0, 50.0],
        [0.0, 50.0],
        [100.0, 50.0],
    ]
    assert [t.position_arcsec for t in targets[6:8]] == [[1.0, 2.0], [3.0, 4.0]]


@pytest.mark.parametrize(
    "override, key, expected",
    [
        # a member whose footprint leaves the atmosphere's field: the error names the member
        (["lgs.ring_radius_arcsec=1400"], "services.lgs.0.params", "outside"),
        (["lgs.array.layout=spiral"], "services.lgs.array.layout", "one of ['ring', 'line', 'grid', 'list']"),
        (["lgs.array.count=0"], "services.lgs.array.count", "a member count >= 1"),
        (["lgs.array.bogus=1"], "services.lgs.array.bogus", "one of the array keys"),
        (["lgs.ring_radius_arcsec=-1"], "services.lgs.array.ring_radius_arcsec", "a radius >= 0 arcsec"),
        (["lgs.0.noise=true"], "lgs.0.noise", "a key of the whole array 'lgs'"),
        (["lgs.n_subaps=0"], "services.lgs.0.params.n_subaps", "expected a value > 0"),
        (
            ["science.targets.0.array.layout=ring"],
            "services.science.params.targets[0].array.ring_radius_arcsec",
            "the ring radius",
        ),
        (["dm.enabled=2"], "services.dm.enabled", "true or false"),
        (["lgs.params=1.5"], "services.lgs.params", "a table of parameters"),  # was a TypeError
        (["lgs.process=1"], "services.lgs.0.process", "a process group name"),
    ],
)
def test_errors_in_arrays_name_the_member_or_key(override, key, expected):
    with pytest.raises(ManifestError) as err:
        load_manifest(GLAO, override)
    assert err.value.file == str(GLAO)
    assert err.value.key == key, str(err.value)
    assert expected in err.value.expected, str(err.value)


def test_an_array_into_a_single_input_is_refused():
    with pytest.raises(ManifestError) as err:
        load_manifest(GLAO, ['dm.inputs.commands=["lgs.slopes"]'])
    assert err.value.key == "services.dm.inputs.commands"
    assert "a single source" in err.value.expected and "lgs.0.slopes" in err.value.expected


def test_uncorrected_is_one_switch():
    m = load_manifest(GLAO, ["dm.enabled=false"])
    assert [s.name for s in m.services] == ["atmos", "science"]
    assert m.removed["dm"] == "enabled = false"
    assert "dm_state" in m.removed["recon"]
    assert m.removed["lgs.2"] == "it fed only recon"
    assert [str(e) for e in m.service("science").inputs["layers"]] == ["atmos.layers"]


def test_plain_least_squares_and_open_loop_are_expressible():
    m = load_manifest(GLAO, ["recon.rcond=0", "recon.gain=0"])
    assert m.service("recon").params.rcond == 0.0 and m.service("recon").params.gain == 0.0
    with pytest.raises(ManifestError, match="recon.params.rcond"):
        load_manifest(GLAO, ["recon.rcond=-0.1"])


def test_check_expanded_prints_every_effective_value_and_what_set_changed():
    proc = run_cli(
        "check", GLAO, "--expanded", "--set", "lgs.ring_radius_arcsec=700", "--set", "run.seed=5", check=True
    )
    doc = tomllib.loads(proc.stdout)  # valid TOML
    services = {s["name"]: s for s in doc["services"]}
    assert list(services) == ["atmos", "lgs.0", "lgs.1", "lgs.2", "lgs.3", "lgs.4", "recon", "dm", "science"]
    assert services["lgs.0"]["params"]["position_arcsec"] == pytest.approx([0.0, 700.0])
    assert services["lgs.0"]["params"]["centroider"] == "cog"  # a default, printed
    assert services["lgs.0"]["params"]["telescope_diameter_m"] == 8.0  # from [shared]
    assert services["recon"]["inputs"]["slopes"] == [f"lgs.{i}.slopes" for i in range(5)]
    assert doc["run"]["seed"] == 5
    lines = proc.stdout.splitlines()
    assert "seed = 5   # --set (was 2007)" in lines
    assert sum("--set" in line for line in lines) == 1 + 5  # the seed and five positions, nothing else


def test_array_manifest_runs_as_the_hand_written_one_in_any_placement(tmp_path):
    # glao-2wfs-array.toml declares glao-2wfs.toml's two WFSs as a ring of 2: same positions, same
    # seeds (the WFSs are noiseless, so only the atmosphere draws), hence the same bits; and the same
    # again with one process per service (processes "wfs.0", "wfs.1") over the Zenoh bus, and with the
    # array grouped in one process with the reconstructor (glao-8m's placement).
    sets = [f"recon.cache_dir={tmp_path / 'cache'}", "run.iterations=40", "science.exposure_start=10"]
    grouped = ["wfs.process=loop", "recon.process=loop"]
    runs = {}
    for tag, name, single, more in (
        ("hand", "glao-2wfs", True, []),
        ("array", "glao-2wfs-array", True, []),
        ("array-procs", "glao-2wfs-array", False, []),
        ("array-grouped", "glao-2wfs-array", False, grouped),
    ):
        res = launch(
            MANIFESTS / f"{name}.toml", tmp_path / tag, overrides=sets + more, single_process=single, progress=False
        )
        assert res.status == "completed", res.error
        runs[tag] = res
    assert runs["array"].summary["run"]["placement"] != runs["array-procs"].summary["run"]["placement"]
    assert runs["array-grouped"].summary["run"]["placement"] not in (
        runs["array"].summary["run"]["placement"],
        runs["array-procs"].summary["run"]["placement"],
    )
    for target in ("h", "off"):
        ref = fits.getdata(tmp_path / "hand" / f"science_{target}.fits")
        for tag in ("array", "array-procs", "array-grouped"):
            np.testing.assert_array_equal(fits.getdata(tmp_path / tag / f"science_{target}.fits"), ref)
            assert runs[tag].summary["science"][target]["strehl"] == runs["hand"].summary["science"][target]["strehl"]
