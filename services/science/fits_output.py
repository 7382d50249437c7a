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
    """Write the science camera's PSFs to a FITS file, atomically.

    The file is written to a temporary file in the same directory and renamed over ``path``, so an
    interrupted run never leaves a torn file.

    Parameters
    ----------
    path : Path
        Destination FITS file; its directory must exist.
    long_exposure : ndarray, shape (N, N)
        Long-exposure PSF (sum 1), the primary HDU; stored as float32.
    diffraction : ndarray, shape (N, N)
        Diffraction-limited PSF, extension DIFFRACTION; stored as float32.
    last : ndarray, shape (N, N)
        Instantaneous PSF of the last frame, extension INSTANT; stored as float32.
    cards : dict of str to tuple (value, comment)
        Primary header cards. Must hold ``PIXSCALE`` (arcsec per pixel) and ``WAVELEN``
        (wavelength, m), which are copied to the DIFFRACTION and INSTANT headers; ``METEVERY``
        (metrics cadence m, 1 by default) labels the Strehl series.
    strehl_series : ndarray, shape (K,), optional
        Instantaneous Strehl (PSF peak) of loop iterations 0, m, 2m, …, extension STREHLTS;
        stored as float32. Omitted from the file when None.
    """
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
