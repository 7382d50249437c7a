"""Angle conversions, defined once: SI (radians) inside, arcseconds at the edges (manifests, outputs).

``ARCSEC`` is one arcsecond in radians (multiply a value in arcsec by it); ``RAD_TO_ARCSEC`` and
``RAD_TO_MAS`` convert radians to arcseconds and milliarcseconds for outputs and displays.
"""

from __future__ import annotations

import math

ARCSEC = math.pi / 180 / 3600  # rad per arcsec
RAD_TO_ARCSEC = 180.0 / math.pi * 3600.0  # arcsec per rad
RAD_TO_MAS = 180.0 / math.pi * 3600e3  # milliarcsec per rad

__all__ = ["ARCSEC", "RAD_TO_ARCSEC", "RAD_TO_MAS"]
