"""services/wfs: Shack-Hartmann wavefront sensor (stage: ShackHartmannWFS)."""

from services.wfs.stage import ShackHartmannParams, ShackHartmannWFS

__all__ = ["ShackHartmannParams", "ShackHartmannWFS"]
