"""Per-stage randomness: one SeedSequence(run seed) spawned by service name."""

import zlib

import numpy as np


def stage_rng(run_seed: int, service: str) -> np.random.Generator:
    """Generator of one service; independent of which other services exist or where they run."""
    ss = np.random.SeedSequence(entropy=int(run_seed), spawn_key=(zlib.crc32(service.encode()),))
    return np.random.Generator(np.random.PCG64(ss))
