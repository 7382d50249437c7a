"""services/recon: reconstructors and controllers (stage: Reconstructor — MVM by TSVD/Tikhonov, SOR, sparse LS, FTR)."""

from .ftr import FTRReconstructor
from .stage import Reconstructor, ReconParams

__all__ = ["Reconstructor", "ReconParams", "FTRReconstructor"]
