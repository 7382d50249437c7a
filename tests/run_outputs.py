"""What two runs are compared on: the science summary, the iterations done and every PSF HDU."""

from __future__ import annotations

import json

from astropy.io import fits


def science_outputs(summary_dir, fits_dir=None):
    """(science summary, iterations done, {target: [HDU data, ...]}) of a finished run; the FITS may
    sit in another folder than summary.json (another host's output)."""
    s = json.loads((summary_dir / "summary.json").read_text())
    psfs = {}
    for name in s["science"]:
        with fits.open((fits_dir or summary_dir) / f"science_{name}.fits") as hdus:
            psfs[name] = [h.data.copy() for h in hdus]
    return s["science"], s["run"]["iterations_done"], psfs
