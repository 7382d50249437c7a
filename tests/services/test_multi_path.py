"""One reconstructor, several WFSs and DMs (one interaction matrix over all): GLAO/MCAO plumbing."""

from __future__ import annotations


from aosim.runtime.launcher import launch
from tests.helpers import MANIFESTS


def run(tmp_path, name, *sets, tag):
    res = launch(
        MANIFESTS / f"{name}.toml",
        tmp_path / tag,
        overrides=[f"recon.cache_dir={tmp_path / 'cache'}", *sets],
        single_process=True,
        progress=False,
    )
    assert res.status == "completed", res.error
    return res.summary


def test_tip_tilt_mirror_and_zonal_dm_driven_together(tmp_path):
    closed = run(tmp_path, "scao-2dm", tag="closed")
    open_ = run(tmp_path, "scao-2dm", "recon.gain=1e-6", tag="open")
    assert closed["recon"]["recon"]["n_commands"] == 2 + 241
    assert closed["dms"]["ttm"]["n_commands"] == 2
    assert closed["science"]["h"]["strehl"] > 0.7
    assert closed["science"]["h"]["strehl"] > 5 * open_["science"]["h"]["strehl"]


def test_two_wfs_drive_a_modal_dm(tmp_path):
    closed = run(tmp_path, "glao-2wfs", tag="closed")
    open_ = run(tmp_path, "glao-2wfs", "recon.gain=1e-6", tag="open")
    assert closed["recon"]["recon"]["n_slopes"] == 2 * 416
    assert closed["recon"]["recon"]["n_commands"] == 54
    for target in ("h", "off"):
        assert closed["science"][target]["strehl"] > 5 * open_["science"][target]["strehl"], target
    # the on-axis target lies between the two guide stars: better corrected than the one outside
    assert closed["science"]["h"]["strehl"] > closed["science"]["off"]["strehl"]
