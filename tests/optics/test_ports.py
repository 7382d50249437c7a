"""Typed port contracts (aosim.ports): the wire dicts are those the stages always sent, the types read
them back, and what the DM states about its influence is what its surface does."""

from __future__ import annotations

import numpy as np
import pytest

from aosim.ports import CommandsMeta, DMStateMeta, ImageMeta, InfluenceMeta, SlopesMeta, StrehlMeta, content_key
from aosim.compose.manifest import load_manifest
from aosim.services.dm.mirrors import ZonalDM
from tests.helpers import COMPOSE


@pytest.fixture(scope="module")
def scao():
    return load_manifest(COMPOSE / "scao-8m.toml")


def test_wire_keys_and_order_are_unchanged(scao):
    """The keys (in order) each stage put in its static metadata before the types existed."""
    specs = scao.specs
    assert list(specs["wfs"]["slopes"].meta) == [
        "kind",
        "n_subaps",
        "subap_pitch_m",
        "valid",
        "n_valid",
        "calibration_key",
        "producer",
    ]
    assert list(specs["dm"]["state"].meta) == [
        "kind",
        "dm_kind",
        "n_commands",
        "altitude_m",
        "calibration_key",
        "n_actuators",
        "pitch_m",
        "coupling",
        "active",
        "influence",
        "producer",
    ]
    assert list(specs["recon"]["commands"].meta) == ["kind", "slices", "producer"]
    assert specs["recon"]["commands"].meta["slices"] == {"dm": [0, 241]}
    assert list(specs["wfs"]["spots"].meta) == ["kind", "producer"]
    assert list(specs["science"]["psf"].meta) == ["kind", "targets", "producer"]
    assert specs["science"]["strehl"].meta["targets"] == ["h"]


def test_types_read_back_what_the_stages_wrote(scao):
    slopes = SlopesMeta.from_meta(scao.specs["wfs"]["slopes"].meta)
    assert (slopes.n_subaps, slopes.subap_pitch_m, slopes.n_valid, slopes.producer) == (16, 0.5, 208, "wfs")
    assert slopes.valid.dtype == bool and slopes.valid.shape == (16, 16) and int(slopes.valid.sum()) == 208
    assert slopes.to_meta() == scao.specs["wfs"]["slopes"].meta
    dm = DMStateMeta.from_meta(scao.specs["dm"]["state"].meta)
    assert (dm.dm_kind, dm.n_commands, dm.n_actuators, int(dm.active.sum())) == ("zonal", 241, 17, 241)
    assert dm.influence == InfluenceMeta("gaussian", 0.15, 0.5, dm.influence.flat_gain)
    assert dm.to_meta() == scao.specs["dm"]["state"].meta
    assert CommandsMeta.from_meta(scao.specs["recon"]["commands"].meta).slices == {"dm": (0, 241)}
    assert ImageMeta.from_meta(scao.specs["science"]["psf"].meta) == ImageMeta("psf", ("h",))
    assert StrehlMeta.from_meta(scao.specs["science"]["strehl"].meta).targets == ("h",)
    # a view frame leaves the long valid list off: the type says so instead of failing
    view = {k: v for k, v in scao.specs["wfs"]["slopes"].meta.items() if k != "valid"}
    assert SlopesMeta.from_meta(view).valid is None and SlopesMeta.from_meta(view).n_valid == 208
    with pytest.raises(Exception, match="kind 'slopes'"):
        SlopesMeta.from_meta(scao.specs["dm"]["state"].meta)


def test_the_stated_flat_gain_is_the_surface_of_a_flat_command():
    """17 × 17 actuators at 0.5 m on a grid of 8 pixels per pitch (odd size: the centre actuator sits on a
    pixel centre): the surface there for a unit command on every actuator is the DM's flat_gain. The
    surface is two float32 GEMMs of 17 terms each (relative rounding ≤ 2·17·2⁻²⁴ ≈ 2e-6); the neglected
    lattice terms beyond 4 pitches are 0.15²⁵ ≈ 3e-21."""
    dm = ZonalDM(17, 0.5, 0.15, grid_px=8 * 16 + 1, pixel_scale_m=0.5 / 8)
    surface = dm.surface(np.ones(dm.n_commands, np.float32))
    centre = surface[64, 64]
    assert centre == pytest.approx(dm.flat_gain, rel=2e-6)
    assert dm.flat_gain == sum(0.15 ** (i * i) for i in range(-4, 5)) ** 2


def test_content_key_is_the_keys_the_stages_always_built():
    import hashlib
    import json

    parts = ["services.wfs.stage.ShackHartmannWFS", {"n_subaps": 16, "wavelength_m": 6e-7}]
    assert content_key(parts) == hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:16]
    assert content_key(parts, length=24) == hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:24]
    assert content_key("abc/gpu") == hashlib.sha256(b"abc/gpu").hexdigest()[:16]
    assert content_key(parts) != content_key([parts[0], {**parts[1], "n_subaps": 17}])
