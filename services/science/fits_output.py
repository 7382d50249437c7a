"""FITS files of the science camera, written atomically (an interrupted run never leaves a torn file)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def write_psf_fits(
    path: Path,
    long_exposure: np.ndarray,
    diffraction: np.ndarray,
    last: np.ndarray,
    cards: dict,
    strehl_series: np.ndarray | None = None,
) -> None:
    """Primary HDU: long-exposure PSF (sum 1); extensions DIFFRACTION, INSTANT (last frame) and
    STREHLTS (instantaneous Strehl of loop iterations 0, m, 2m, …, float32, m = card METEVERY, 1 by default)."""
    from astropy.io import fits  # here: astropy only when a file is written (docs/startup.md)

    primary = fits.PrimaryHDU(np.asarray(long_exposure, dtype=np.float32))
    for key, (value, comment) in cards.items():
        primary.header[key] = (value, comment)
    hdus = fits.HDUList(
        [
            primary,
            fits.ImageHDU(np.asarray(diffraction, dtype=np.float32), name="DIFFRACTION"),
            fits.ImageHDU(np.asarray(last, dtype=np.float32), name="INSTANT"),
        ]
    )
    for h in hdus[1:]:
        h.header["PIXSCALE"] = primary.header["PIXSCALE"], "arcsec per pixel"
        h.header["WAVELEN"] = primary.header["WAVELEN"], "wavelength [m]"
    if strehl_series is not None:
        ts = fits.ImageHDU(np.asarray(strehl_series, dtype=np.float32), name="STREHLTS")
        every = int(cards.get("METEVERY", (1, ""))[0])
        ts.header["COMMENT"] = f"instantaneous Strehl (PSF peak) of loop iterations 0, {every}, {2 * every}, ..."
        hdus.append(ts)
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".fits")
    os.close(fd)
    try:
        hdus.writeto(tmp, overwrite=True)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
