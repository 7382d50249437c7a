"""services/wfs: Shack-Hartmann wavefront sensor (stage: ShackHartmannWFS)."""

from aosim.services.wfs.stage import ShackHartmannParams, ShackHartmannWFS

__all__ = ["ShackHartmannParams", "ShackHartmannWFS"]
