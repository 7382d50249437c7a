"""services/wfs: Shack-Hartmann wavefront sensor (stage: ShackHartmannWFS)."""

from .stage import ShackHartmannParams, ShackHartmannWFS

__all__ = ["ShackHartmannParams", "ShackHartmannWFS"]
