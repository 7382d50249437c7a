"""The public stage contract: every hook declared on ``aosim.Stage``, ``close()`` called by the runtime,
``ParamError`` with structured ``key`` and ``expected``."""

from __future__ import annotations

import json

import pytest

import aosim
from aosim.errors import ParamError
from aosim.compose.params import build_params
from aosim.optics.shack_hartmann_sensor import ShackHartmannParams
from tests.helpers import HANG_GUARD_S, MANIFESTS, run_cli

LOOP = MANIFESTS / "loop.toml"


def test_the_stage_contract_is_public_and_complete():
    for name in ("Stage", "In", "Out", "Output", "PortSpec"):
        assert getattr(aosim, name).__module__ == "aosim.stage"
    stage = aosim.Stage("s", None, None)
    # the defaults the runtime relies on instead of probing with hasattr
    assert aosim.Stage.live_params == ()
    assert stage.control_arrays() == {}
    assert stage.params_changed("any.path") is None
    assert stage.close() is None
    assert stage.finish() == {}


@pytest.mark.parametrize("placement", ["single", "processes", "failed"])
def test_the_runtime_closes_every_stage(tmp_path, placement):
    """close() runs when a stage's process ends: one process, one per service, and after a failure."""
    args = [
        "up",
        LOOP,
        "--out",
        tmp_path,
        "--quiet",
        "--run-id",
        f"rt-close-{placement}",
        "--set",
        "sink.close_marker=true",
        "--set",
        "bigsink.close_marker=true",
    ]
    if placement == "single":
        args.append("--single-process")
    if placement == "failed":
        args += ["--single-process", "--set", "src.fail_at=10"]
    proc = run_cli(*args, timeout=HANG_GUARD_S)
    assert proc.returncode == (1 if placement == "failed" else 0), proc.stderr
    for sink in ("sink", "bigsink"):
        closed = json.loads((tmp_path / f"closed_{sink}.json").read_text())
        assert closed["count"] == (10 if placement == "failed" else 50)


def test_param_error_has_key_and_expected():
    with pytest.raises(ParamError) as info:
        build_params(ShackHartmannParams, {"telescope_diameter_m": -1.0, "pupil_pixels": 64}, "wfs.params")
    assert info.value.key == "wfs.params.telescope_diameter_m"
    assert info.value.expected == "expected a value > 0.0 m, got -1.0"
    assert str(info.value) == f"{info.value.key}: {info.value.expected}"
    # a stage's validate() raises the one-argument form: the key is the first part of the message
    legacy = ParamError("n_subaps: 3 sub-apertures do not tile the pupil")
    assert (legacy.key, legacy.expected) == ("n_subaps", "3 sub-apertures do not tile the pupil")
    with pytest.raises(ParamError) as info:
        build_params(ShackHartmannParams, {"telescope_diameter_m": 8.0, "pupil_pixels": 64, "n_subaps": 5}, "wfs")
    assert info.value.key == "wfs" and info.value.expected.startswith("n_subaps: 5 sub-apertures do not tile")
