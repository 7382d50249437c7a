"""The LGS tip-tilt indetermination (issue #16 item 5, one part): ``remove_tip_tilt`` on the LGS WFSs,
tip-tilt from a natural-star sensor, in closed loop (tests/manifests/glao-tiny.toml, one process).

At 1.65 µm with r0 = 0.42 m there (0.1 m at 500 nm) on a 2 m pupil, tip-tilt is most of the phase
variance (Noll: 0.896 of 1.030 (D/r0)^(5/3) rad² for Kolmogorov), so a loop that cannot see it loses most
of its Strehl, and one that takes it from an NGS gets it back; the seeds are fixed, so the comparisons are
of deterministic runs, and the margins (factors of 1.5) are far from what the tip-tilt share implies."""

from __future__ import annotations

import pytest

from aosim.runtime.launcher import launch
from tests.conftest import MANIFESTS

pytestmark = pytest.mark.timeout(900)


def _run(tmp_path, tag, *sets):
    res = launch(MANIFESTS / "glao-tiny.toml", tmp_path / tag, single_process=True, progress=False,
                 overrides=[f"recon.cache_dir={tmp_path / 'cache'}", "recon.rcond=1e-3", *sets])
    assert res.status == "completed", res.error
    return res.summary


def test_lgs_without_tip_tilt_needs_the_ngs(tmp_path):
    ideal = _run(tmp_path, "ideal")                                          # LGSs measure tip-tilt
    blind = _run(tmp_path, "blind", "wfs.remove_tip_tilt=true")              # ... they cannot
    ngs = _run(tmp_path, "ngs", "wfs.remove_tip_tilt=true", "ngs.enabled=true")   # tip-tilt from the NGS
    assert "ngs" not in ideal["services"] and "ngs" in ngs["services"]
    assert ngs["recon"]["recon"]["n_slopes"] == ideal["recon"]["recon"]["n_slopes"] + 2 * 4
    for target in ("f0", "f1", "f2"):
        s_ideal, s_blind, s_ngs = (r["science"][target]["strehl"] for r in (ideal, blind, ngs))
        assert s_blind * 1.5 < s_ideal, (target, s_blind, s_ideal)
        assert s_blind * 1.5 < s_ngs, (target, s_blind, s_ngs)
        # without tip-tilt control the tip-tilt-removed residual stays corrected, the full one does not
        b = blind["science"][target]
        assert b["residual_tt_removed_rms_nm"] < 0.6 * b["residual_rms_nm"], b
