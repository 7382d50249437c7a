"""services/recon: reconstructors and controllers (stage: Reconstructor — MVM by TSVD/Tikhonov, SOR, sparse LS)."""

from services.recon.stage import Reconstructor, ReconParams

__all__ = ["Reconstructor", "ReconParams"]
