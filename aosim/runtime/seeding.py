"""Per-stage randomness: one SeedSequence(run seed) spawned by service name."""

import zlib

import numpy as np


def stage_rng(run_seed: int, service: str) -> np.random.Generator:
    """Return the random generator of one service.

    It is independent of which other services exist or where they run.

    Parameters
    ----------
    run_seed : int
        The run's seed (``run.seed``).
    service : str
        Whose random stream it draws: the service's name (a shard member: its sharded service's,
        ``ServiceSpec.seed_name``).

    Returns
    -------
    numpy.random.Generator
        A PCG64 generator seeded by ``SeedSequence(run_seed)`` spawned by the CRC-32 of ``service``.
    """
    ss = np.random.SeedSequence(entropy=int(run_seed), spawn_key=(zlib.crc32(service.encode()),))
    return np.random.Generator(np.random.PCG64(ss))
