"""The in-process Python API: ``aosim.load`` (an editable manifest), ``aosim.simulate`` (bit-identical
to ``aosim up --single-process``), ``aosim.params`` / ``aosim params IMPL`` (offline parameter lists)."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

import aosim
from aosim.compose.catalogue import shipped_manifests
from aosim.compose.document import ManifestDocument
from aosim.compose.toml_text import dumps
from aosim.errors import AosimError, ManifestError
from aosim.runtime.simulate import Result
from tests.helpers import COMPOSE, HANG_GUARD_S, MANIFESTS, run_cli


@pytest.mark.parametrize(
    "path", sorted(shipped_manifests().values()) + sorted(MANIFESTS.glob("*.toml")), ids=lambda p: p.name
)
def test_toml_text_reads_back_to_the_same_manifest(path):
    raw = tomllib.loads(path.read_text())
    assert tomllib.loads(dumps(raw)) == raw


def test_toml_text_values():
    raw = {
        "run": {
            "name": "a",
            "x": float("inf"),
            "tiny": 1e-300,
            "s": 'q"\\\n\x7fé',
            "np": np.float32(0.1),
            "i": np.int64(3),
            "arr": np.arange(3),
            "none": None,
        }
    }
    back = tomllib.loads(dumps(raw))["run"]
    assert back["x"] == float("inf") and back["tiny"] == 1e-300 and back["s"] == 'q"\\\n\x7fé'
    assert back["np"] == float(np.float32(0.1)) and back["i"] == 3 and back["arr"] == [0, 1, 2]
    assert "none" not in back
    with pytest.raises(AosimError, match=r"run\.bad: expected a TOML value"):
        dumps({"run": {"bad": object()}})


def test_load_by_name_and_path_and_edit():
    m = aosim.load("scao-8m")
    assert isinstance(m, ManifestDocument) and m.source == COMPOSE / "scao-8m.toml"
    assert aosim.load(COMPOSE / "scao-8m.toml").raw == m.raw
    # attribute and mapping access reach the same tables
    assert m.run.iterations == m["run"]["iterations"] == 500
    assert m.services.atmos.params.r0_m == m["services"]["atmos"]["params"]["r0_m"] == m["atmos.r0_m"] == 0.16
    assert m.services[0].name == "atmos" and m.services.names == ["atmos", "wfs", "recon", "dm", "science"]
    m.services.atmos.params.r0_m = np.float64(0.12)
    m.run.iterations = np.int64(10)
    m.services.science.params.targets[0].wavelength_m = 2.2e-6
    m.set("recon.gain", 0.3).set("services.atmos.params.layers[0].wind_speed_ms", 5)
    m["services.wfs.params.noise"] = True
    raw = m.raw
    assert raw["services"][0]["params"]["r0_m"] == 0.12 and type(raw["run"]["iterations"]) is int
    assert raw["services"][4]["params"]["targets"][0]["wavelength_m"] == 2.2e-6
    assert raw["services"][2]["params"]["gain"] == 0.3
    assert raw["services"][0]["params"]["layers"][0]["wind_speed_ms"] == 5
    assert raw["services"][1]["params"]["noise"] is True
    assert m.get("services.atmos.params.layers[0].wind_speed_ms") == m.get("atmos.layers.0.wind_speed_ms") == 5
    compiled = m.check()
    assert compiled.service("atmos").params.r0_m == 0.12 and compiled.run.iterations == 10
    # a copy is independent; the shipped file is untouched
    c = m.copy()
    c.run.iterations = 3
    assert m.run.iterations == 10 and aosim.load("scao-8m").run.iterations == 500
    with pytest.raises(AttributeError, match="L0_m|not in the manifest"):
        m.services.dm.params.no_such
    with pytest.raises(KeyError, match="no such service"):
        m.services["nope"]


def test_edits_are_validated_naming_the_key():
    m = aosim.load("scao-8m")
    m.services.atmos.params.r0_m = 0.0
    with pytest.raises(ManifestError, match=r"scao-8m\.toml: services\.atmos\.params\.r0_m: expected a value > 0"):
        m.check()
    with pytest.raises(ManifestError, match=r"services\.atmos\.params\.r0_m"):
        aosim.simulate(m, iterations=1)
    with pytest.raises(ManifestError, match="no service 'nope'"):
        aosim.load("scao-8m").set("nope.x", 1)
    with pytest.raises(ManifestError, match="shipped manifest"):
        aosim.load("no-such-manifest")


def test_reprs_name_the_manifest_and_services():
    m = aosim.load("scao-8m")
    text, page = repr(m), m._repr_html_()
    for name in ("scao-8m", "atmos", "services.wfs:ShackHartmannWFS", "r0_m=0.16"):
        assert name in text
    assert "<table>" in page and "services.recon:Reconstructor" in page


def test_simulate_is_bit_identical_to_up_single_process(tmp_path):
    """aosim.simulate(...) against `aosim up --single-process` with the same edits, one given as the
    path an error prints: PSFs, diffraction PSFs, Strehl series and the science figures are equal."""
    cache = tmp_path / "cache"
    sets = {"recon.cache_dir": str(cache), "science.exposure_start": 5}
    run_cli(
        "up",
        "scao-8m",
        "--single-process",
        "--quiet",
        "--out",
        tmp_path / "cli",
        "--iterations",
        30,
        "--set",
        f"recon.cache_dir={cache}",
        "--set",
        "science.exposure_start=5",
        "--set",
        "services.atmos.params.r0_m=0.12",
        "--set",
        "run.seed=4",
        check=True,
        timeout=HANG_GUARD_S,
    )
    m = aosim.load("scao-8m")
    m.services.atmos.params.r0_m = 0.12
    result = aosim.simulate(m, iterations=30, set=sets, seed=4, out_dir=tmp_path / "api")
    cli = Result.read(tmp_path / "cli")
    assert result.status == "completed" and result.targets == ["h"] == cli.targets
    for field in ("psf", "diffraction", "strehl_series"):
        a, b = getattr(result, field)["h"], getattr(cli, field)["h"]
        assert a.dtype == b.dtype == np.float32 and np.array_equal(a, b), field
    assert result.psf["h"].ndim == 2 and abs(float(result.psf["h"].sum()) - 1) < 1e-3
    assert result.strehl_series["h"].shape == (30,)
    assert np.array_equal(result.series_iterations["h"], np.arange(30))
    assert result.summary["science"] == cli.summary["science"]
    assert result.strehl["h"] == cli.summary["science"]["h"]["strehl"]
    assert result.summary == json.loads((tmp_path / "api" / "summary.json").read_text())
    # what ran is kept beside the outputs, and the caller's manifest is not changed
    ran = tomllib.loads((tmp_path / "api" / "manifest.toml").read_text())
    assert ran["run"]["iterations"] == 30 and ran["run"]["seed"] == 4 and m.run.iterations == 500
    assert "Strehl" in repr(result) and "<table>" in result._repr_html_()


def test_simulate_to_a_temporary_folder_keeps_results_in_memory(tmp_path):
    result = aosim.simulate(MANIFESTS / "loop.toml", iterations=4)
    assert result.out_dir is None and result.summary["run"]["iterations_done"] == 4
    assert "in memory" in repr(result)


def test_params_lists_units_defaults_ranges_and_docs():
    listing = aosim.params("services.wfs:ShackHartmannWFS")
    n = listing["n_subaps"]
    assert (n.type, n.default, n.range, n.required) == ("int", 16, "> 0", False)
    assert n.doc == "sub-apertures across the pupil"
    assert listing["wavelength_m"].units == "m" and listing["telescope_diameter_m"].required
    assert listing["centroider"].range == "one of ['cog', 'tcog', 'wcog']"
    science = aosim.params("services.science:ScienceCamera")
    assert science["targets[].wavelength_m"].units == "m" and science["targets"].type == "list[TargetParams]"
    assert "NAME" in repr(listing) and "<table>" in listing._repr_html_()
    from aosim.services.dm import DeformableMirror

    assert aosim.params(DeformableMirror).names() == aosim.params("services.dm:DeformableMirror").names()


def test_params_cli_prints_a_table_and_json_and_one_line_errors():
    shown = run_cli("params", "services.recon:Reconstructor", check=True)
    assert shown.stdout.splitlines()[1].split()[:6] == ["NAME", "TYPE", "UNITS", "DEFAULT", "RANGE", "DOC"]
    assert any(line.startswith("gain ") and ">= 0, < 2" in line for line in shown.stdout.splitlines())
    as_json = json.loads(run_cli("params", "services.recon:Reconstructor", "--json", check=True).stdout)
    assert {
        "name": "gain",
        "type": "float",
        "units": "",
        "default": 0.5,
        "required": False,
        "range": ">= 0, < 2",
        "doc": "integrator gain; 0: open loop (commands stay 0)",
    }.items() <= next(p for p in as_json if p["name"] == "gain").items()
    bad = run_cli("params", "services.wfs:Nope")
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0
    assert "services.wfs:Nope" in bad.stderr and "class 'Nope'" in bad.stderr
