"""Manifest validation: every error names the file, the key and what was expected."""

from __future__ import annotations

import textwrap

import pytest

from aosim.errors import ManifestError
from aosim.compose.manifest import load_manifest
from tests.helpers import COMPOSE, MANIFESTS

BASE = """
[run]
name = "t"
iterations = 3

[shared]
telescope_diameter_m = 8.0
pupil_pixels = 32

[[services]]
name = "atmos"
impl = "services.atmos:Atmosphere"
[services.params]
r0_m = 0.15
field_radius_arcsec = 10.0
layers = [{ height_m = 0.0, cn2_fraction = 1.0, wind_speed_ms = 10.0 }]

[[services]]
name = "science"
impl = "services.science:ScienceCamera"
[services.params]
targets = [{ name = "h", wavelength_m = 1.65e-6 }]
"""


def write(tmp_path, text, name="m.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def expect_error(path, key_fragment, expected_fragment, overrides=()):
    with pytest.raises(ManifestError) as info:
        load_manifest(path, list(overrides))
    err = info.value
    assert err.file == str(path)
    assert key_fragment in err.key, (err.key, str(err))
    assert expected_fragment in err.expected, str(err)
    assert str(path) in str(err) and key_fragment in str(err)
    return err


def test_shipped_manifests_validate():
    for p in sorted(COMPOSE.glob("*.toml")) + sorted(MANIFESTS.glob("*.toml")):
        m = load_manifest(p)
        assert m.services and m.order


def test_base_is_valid(tmp_path):
    m = load_manifest(write(tmp_path, BASE))
    assert m.order == ["atmos", "science"]
    assert m.service("science").params.pupil_pixels == 32  # from [shared]


def test_unknown_top_level_key(tmp_path):
    expect_error(write(tmp_path, BASE + "\n[telescope]\nd = 1\n"), "telescope", "one of the sections")


def test_unknown_service_key(tmp_path):
    expect_error(
        write(tmp_path, BASE.replace('name = "science"', 'name = "science"\nplace = "x"')),
        "services[1].place",
        "one of",
    )


def test_unknown_parameter(tmp_path):
    expect_error(
        write(tmp_path, BASE.replace("r0_m = 0.15", "r0_m = 0.15\nr00 = 1")),
        "services.atmos.params.r00",
        "unknown parameter",
    )


def test_wrong_type(tmp_path):
    expect_error(
        write(tmp_path, BASE.replace("r0_m = 0.15", 'r0_m = "big"')), "services.atmos.params.r0_m", "expected a number"
    )


def test_nonpositive_r0(tmp_path):
    expect_error(write(tmp_path, BASE.replace("r0_m = 0.15", "r0_m = 0.0")), "services.atmos.params.r0_m", "> 0")


def test_negative_diameter(tmp_path):
    expect_error(
        write(tmp_path, BASE.replace("telescope_diameter_m = 8.0", "telescope_diameter_m = -8.0")),
        "telescope_diameter_m",
        "> 0",
    )


def test_fractions_must_sum_to_one(tmp_path):
    expect_error(
        write(tmp_path, BASE.replace("cn2_fraction = 1.0", "cn2_fraction = 0.5")), "services.atmos.params", "sum to 1"
    )


def test_input_nothing_publishes(tmp_path):
    text = BASE + '\n[services.inputs]\nlayers = ["atmos.screens"]\n'
    expect_error(write(tmp_path, text), "services.science.inputs.layers", "nothing publishes atmos.screens")
    text = BASE + '\n[services.inputs]\nlayers = ["dm.surface@1"]\n'
    expect_error(write(tmp_path, text), "services.science.inputs.layers", "no service 'dm'")


def test_cycle_without_delay(tmp_path):
    text = (MANIFESTS / "loop.toml").read_text().replace("mix.out@1", "mix.out")
    expect_error(write(tmp_path, text), "services.mix.inputs", "cycle without delay: mix -> mix")


def test_unknown_implementation(tmp_path):
    expect_error(
        write(tmp_path, BASE.replace("services.science:ScienceCamera", "services.nope:Camera")),
        "services.science.impl",
        "importing 'services.nope' failed",
    )
    expect_error(
        write(tmp_path, BASE.replace("services.science:ScienceCamera", "services.science:Camera")),
        "services.science.impl",
        "a class 'Camera'",
    )
    expect_error(
        write(tmp_path, BASE.replace("services.science:ScienceCamera", "services.science:metrics")),
        "services.science.impl",
        "subclass of aosim.stage.Stage",
    )


def test_footprint_outside_window_is_refused(tmp_path):
    text = BASE.replace("wavelength_m = 1.65e-6 }", "wavelength_m = 1.65e-6, position_arcsec = [60.0, 0.0] }")
    text = text.replace("height_m = 0.0", "height_m = 10000.0")
    expect_error(write(tmp_path, text), "services.science.params", "field_radius_arcsec")


def test_overrides_by_dotted_path(tmp_path):
    path = write(tmp_path, BASE)
    m = load_manifest(
        path,
        [
            "run.iterations=7",
            "atmos.r0_m=0.2",
            "atmos.layers.0.wind_speed_ms=3.5",
            "shared.pupil_pixels=64",
            "science.targets.0.wavelength_m=2.2e-6",
            "science.process=camera",
        ],
    )
    assert m.run.iterations == 7
    a = m.service("atmos").params
    assert a.r0_m == 0.2 and a.layers[0].wind_speed_ms == 3.5 and a.pupil_pixels == 64
    s = m.service("science")
    assert s.params.targets[0].wavelength_m == 2.2e-6 and s.process == "camera"
    expect_error(path, "nosuch.x", "no service 'nosuch'", overrides=["nosuch.x=1"])
    expect_error(path, "services.atmos.params.r0_m", "> 0", overrides=["atmos.r0_m=-1"])


def test_user_implementation_swaps_in(tmp_path, monkeypatch):
    """Any importable module:Class is accepted, without touching aosim."""
    (tmp_path / "my_camera.py").write_text(
        textwrap.dedent("""
        from aosim.services.science import ScienceCamera
        class MyCamera(ScienceCamera):
            pass
    """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    m = load_manifest(write(tmp_path, BASE.replace("services.science:ScienceCamera", "my_camera:MyCamera")))
    assert m.service("science").cls.__name__ == "MyCamera"


def test_bad_toml(tmp_path):
    expect_error(write(tmp_path, "[run\nname='x'"), "-", "valid TOML")


def test_check_cli_prints_graph_and_placement(cli):
    proc = cli("check", COMPOSE / "seeing-8m.toml", check=True)
    assert "atmos" in proc.stdout and "placement:" in proc.stdout and "manifest OK" in proc.stdout
    bad = cli("check", COMPOSE / "seeing-8m.toml", "--set", "atmos.L0_m=-3")
    assert bad.returncode == 2 and "services.atmos.params.L0_m" in bad.stderr and "seeing-8m.toml" in bad.stderr
