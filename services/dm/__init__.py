"""services/dm: deformable mirrors — zonal (Fried geometry), modal (Zernike), tip-tilt (stage: DeformableMirror)."""

from .stage import DeformableMirror, DMParams

__all__ = ["DeformableMirror", "DMParams"]
