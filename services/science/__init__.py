"""services/science: science camera (stage: ScienceCamera) — PSFs, Strehl, FWHM, encircled energy."""

from .stage import ScienceCamera, ScienceParams, TargetParams

__all__ = ["ScienceCamera", "ScienceParams", "TargetParams"]
