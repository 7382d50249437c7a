"""services/recon: reconstructors and controllers (stage: Reconstructor — MVM by TSVD/Tikhonov, SOR, sparse LS, FTR)."""

from aosim.services.recon.ftr import FTRReconstructor
from aosim.services.recon.stage import Reconstructor, ReconParams

__all__ = ["Reconstructor", "ReconParams", "FTRReconstructor"]
