"""What the launcher hands a worker: its process's part of the validated manifest.

Validating a manifest imports every stage's code (its parameters, ports and output specs are the
stage classes'), and a worker that validated the whole manifest again imported every stage's code
too: with one process per service that was most of the start-up (bench/RESULTS.md §9). The launcher
has validated the manifest and compiled the plan already, so it writes, for each of its processes,
the manifest with only that process's stages: the other services keep their name, placement, inputs
and random stream (what the lockstep and the plan need of them) but not their class or parameters,
so unpickling the part imports the process's own stages only.

A part is trusted input: written by this run's launcher into its private (0700) plan directory, for
a worker of the same installation (like :meth:`aosim.compose.plan.Plan.to_bytes`).
"""

from __future__ import annotations

import copy
import dataclasses
import pickle
from pathlib import Path

PART_SCHEMA = 1


def process_part(manifest, process: str):
    """Return the manifest as process ``process`` needs it.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The validated manifest (``load_manifest``).
    process : str
        A process group of the manifest.

    Returns
    -------
    Manifest
        A copy whose services outside ``process`` have ``cls = None`` and ``params = None``; its
        ``raw`` is empty (the part is built from the validated manifest, never re-validated).

    Raises
    ------
    KeyError
        If ``process`` is not a process group of the manifest.
    """
    if process not in manifest.processes:
        raise KeyError(process)
    part = copy.copy(manifest)  # keeps ``order`` and ``specs``, set on the instance by check_graph
    part.services = [
        s if s.process == process else dataclasses.replace(s, cls=None, params=None) for s in manifest.services
    ]
    part.raw = {}
    return part


def part_file(directory: Path, process: str) -> Path:
    """Return where the part of ``process`` is written in the launcher's plan directory.

    Parameters
    ----------
    directory : Path
        The launcher's plan directory.
    process : str
        A process group (letters, digits, ``-``, ``_`` and ``.``: manifest.py's ``_MEMBER_RE``).

    Returns
    -------
    Path
        ``directory / "part-{process}.bin"``.
    """
    return Path(directory) / f"part-{process}.bin"


class _PartPickler(pickle.Pickler):
    """Pickle the classes :mod:`aosim.compose.shards` makes at validation as the call that makes them.

    A shard member's class or a gather's is in no module's namespace, so it is pickled as the call
    that makes it again.
    """

    def reducer_override(self, obj):
        from aosim.compose import shards

        if isinstance(obj, type) and obj.__module__ == shards.__name__:
            made = vars(obj)  # the attributes shards.gather_class / shard_class set on the class
            if issubclass(obj, shards.Gather) and obj is not shards.Gather:
                return shards.gather_class, (getattr(obj, "parent"), getattr(obj, "whole_specs"))
            if "shard" in made and "parent" in made:
                return shards.shard_class, (made["parent"], made["shard"])
        return NotImplemented


def write_parts(manifest, processes: list[str], directory: Path) -> None:
    """Write the part of every process in ``processes`` into ``directory`` (:func:`part_file`).

    Parameters
    ----------
    manifest : Manifest
        The validated manifest.
    processes : list of str
        Process groups of the manifest.
    directory : Path
        The launcher's private plan directory (it must exist).
    """
    for p in processes:
        with open(part_file(directory, p), "wb") as f:
            _PartPickler(f, protocol=pickle.HIGHEST_PROTOCOL).dump(
                {"schema": PART_SCHEMA, "part": process_part(manifest, p)}
            )


def read_part(path: Path):
    """Read the part :func:`write_parts` wrote; imports the code of that process's stages only.

    Parameters
    ----------
    path : Path
        A part file (:func:`part_file`).

    Returns
    -------
    Manifest
        The process's part of the manifest (:func:`process_part`).

    Raises
    ------
    ValueError
        If the file is not a part written by this version of aosim.
    """
    got = pickle.loads(Path(path).read_bytes())  # noqa: S301 - the launcher's own file, see above
    if not isinstance(got, dict) or got.get("schema") != PART_SCHEMA:
        raise ValueError(f"{path}: not a manifest part written by this version of aosim")
    return got["part"]
