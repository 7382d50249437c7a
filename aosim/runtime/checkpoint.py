"""Checkpoint and resume: the complete state of a run, saved every ``run.checkpoint_every`` iterations.

After iteration K − 1 (K a multiple of ``run.checkpoint_every``) every process writes, into
``<out>/checkpoints/<K:09d>/``, one ``<process>.npz`` (the arrays) and then one ``<process>.json``
(everything else, and the marker that the process's checkpoint is complete), each to a temporary
name and renamed, so a kill at any moment leaves either the whole file or none. What a process
saves:

* every local stage's :meth:`aosim.Stage.state` (phase screens and their generators, integrator,
  DM, calibration, long-exposure sums, noise generators: whatever the stage needs to continue);
* the runtime's in-flight frames: for every source a local stage reads with a delay d ≥ 1, the
  frames of iterations K − d … K − 1 (a local stage's history, or frames from another process,
  which the checkpoint waits for: they are of iterations every process can finish without us).

The launcher writes ``checkpoints/run.json`` (the manifest, its overrides, a key of its content,
the code's key, the calibration length) when the run starts. ``aosim up --resume
DIR`` (:func:`find_resume`) picks the newest K for which every process of the run wrote its file,
refuses (one line, exit 2) if the manifest or the code changed or no complete checkpoint exists,
and every process sets up as usual, then :func:`restore_runner` puts back its stages' state and
the frames in flight, and the loop continues at iteration K. The stages' own ``step`` then computes
exactly what an uninterrupted run computes, so the outputs are bit-identical. The frames are keyed
by source, not by process, so a checkpoint of one placement resumes in another.

Formats: ``.npz`` (``numpy.savez``, no pickles: loaded with ``allow_pickle=False``) and JSON
(floats round-trip exactly through Python's ``repr``; numpy generator states are plain dicts).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

import aosim
from aosim.compose.manifest import impl_module
from aosim.errors import AosimError
from aosim.runtime.inbox import Held
from aosim.stage import InputFrame

SCHEMA = 1
FOLDER = "checkpoints"
RECORD = "run.json"


# ------------------------------------------------------------------ identity
def manifest_key(manifest) -> str:
    """Return the key of a loaded manifest's content after overrides (``Manifest.raw``).

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The loaded manifest.

    Returns
    -------
    str
        32 hex digits (part of a SHA-256).
    """
    text = json.dumps(manifest.raw, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _package_files(manifest) -> list[Path]:
    """Return the source files of aosim and of every stage class the manifest uses (their packages)."""
    roots = {Path(aosim.__file__).parent}
    for s in manifest.services:
        # by the impl string, not s.cls: a worker holds only its own stage classes (handoff.py), and a
        # shard's class is made in aosim.compose.shards; find_spec imports the parent packages only
        spec = importlib.util.find_spec(impl_module(s.impl.partition(":")[0]))
        if spec is not None and spec.origin:
            roots.add(Path(spec.origin).parent)
    files: set[Path] = set()
    for root in roots:
        files.update(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)
    return sorted(files)


_CODE_KEYS: dict[tuple, str] = {}


def code_key(manifest) -> str:
    """Return the key of the code that runs ``manifest``.

    The key covers aosim's version and the content of the source files of aosim and of the
    stages' packages (a changed line of physics changes it).

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The loaded manifest.

    Returns
    -------
    str
        32 hex digits (part of a SHA-256).
    """
    files = _package_files(manifest)
    memo = tuple(files)
    if memo not in _CODE_KEYS:
        h = hashlib.sha256(aosim.__version__.encode())
        for p in files:
            h.update(str(p.name).encode())
            h.update(p.read_bytes())
        _CODE_KEYS[memo] = h.hexdigest()[:32]
    return _CODE_KEYS[memo]


# ------------------------------------------------------------------ state trees
def encode(tree, arrays: dict[str, np.ndarray], prefix: str):
    """Return a JSON-able copy of a state tree, its arrays stored aside.

    Parameters
    ----------
    tree : dict, list, tuple, scalar or ndarray
        Dicts with str keys, lists, scalars, numpy arrays (any shape and dtype).
    arrays : dict of str to ndarray
        Filled in place: each array of ``tree`` under its name.
    prefix : str
        Start of the arrays' names (``"<prefix>#<n>"``).

    Returns
    -------
    dict, list or scalar
        The copy, each array replaced by ``{"$array": name}``.

    Raises
    ------
    TypeError
        For a dict key that is not a str, or a value that is not an array, scalar, list or dict.
    """
    if isinstance(tree, np.ndarray):
        name = f"{prefix}#{len(arrays)}"
        arrays[name] = tree
        return {"$array": name}
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            if not isinstance(k, str):
                raise TypeError(f"state key {k!r} under {prefix!r}: keys must be str")
            out[k] = encode(v, arrays, prefix)
        return out
    if isinstance(tree, (list, tuple)):
        return [encode(v, arrays, prefix) for v in tree]
    if isinstance(tree, np.generic):
        return tree.item()
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return tree
    raise TypeError(f"state under {prefix!r}: {type(tree).__name__} is not an array, scalar, list or dict")


def decode(tree, arrays):
    """Return the tree :func:`encode` made, its arrays read back.

    Parameters
    ----------
    tree : dict, list or scalar
        What :func:`encode` returned (as read from JSON).
    arrays : Mapping[str, ndarray]
        The arrays by name.

    Returns
    -------
    dict, list, scalar or ndarray
        The state tree (tuples come back as lists).
    """
    if isinstance(tree, dict):
        if set(tree) == {"$array"}:
            return np.asarray(arrays[tree["$array"]])
        return {k: decode(v, arrays) for k, v in tree.items()}
    if isinstance(tree, list):
        return [decode(v, arrays) for v in tree]
    return tree


def _plain_meta(value):
    """Return per-frame metadata as JSON (numpy values become lists and scalars, as on the bus)."""
    if isinstance(value, dict):
        return {str(k): _plain_meta(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain_meta(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _write_atomic(path: Path, write) -> None:
    """Call ``write(f)`` on a temporary file beside ``path``, flush it to disk, then rename it."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        mask = os.umask(0)
        os.umask(mask)
        os.fchmod(fd, 0o666 & ~mask)  # as a plain open() would make it, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def folder(out_dir: Path) -> Path:
    """Return the checkpoints folder of a run.

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.

    Returns
    -------
    pathlib.Path
        ``<out_dir>/checkpoints``.
    """
    return Path(out_dir) / FOLDER


def iteration_dir(out_dir: Path, k: int) -> Path:
    """Return the folder of checkpoint ``k``.

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.
    k : int
        The checkpoint's iteration (the loop continues there).

    Returns
    -------
    pathlib.Path
        ``<out_dir>/checkpoints/<k:09d>``.
    """
    return folder(out_dir) / f"{int(k):09d}"


# ------------------------------------------------------------------ the run's record
def clear(out_dir: Path) -> None:
    """Remove an earlier run's checkpoints, for a fresh run (not a resume).

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.
    """
    shutil.rmtree(folder(out_dir), ignore_errors=True)


def start_record(out_dir: Path, manifest, manifest_path, overrides, plan, placement: str) -> None:
    """Write ``checkpoints/run.json`` for a fresh run with checkpoints.

    The record is what :func:`find_resume` checks a resume against.

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.
    manifest : aosim.compose.manifest.Manifest
        The loaded manifest.
    manifest_path : str or pathlib.Path
        Where the manifest came from (recorded resolved when it is a file).
    overrides : sequence of str
        The ``key=value`` overrides given.
    plan : aosim.compose.plan.Plan
        The run's plan (calibration length, total iterations).
    placement : str
        ``"single-process"`` or ``"distributed"``.
    """
    top = folder(out_dir)
    top.mkdir(parents=True, exist_ok=True)
    record = {
        "schema": SCHEMA,
        "aosim_version": aosim.__version__,
        "manifest": str(Path(manifest_path).resolve()) if Path(str(manifest_path)).exists() else str(manifest_path),
        "overrides": list(overrides),
        "manifest_key": manifest_key(manifest),
        "code_key": code_key(manifest),
        "calibration": int(plan.calibration),
        "total_iterations": int(plan.total_iterations),
        "checkpoint_every": int(manifest.run.checkpoint_every),
        "placement": placement,
    }
    _write_atomic(top / RECORD, lambda f: f.write((json.dumps(record, indent=2) + "\n").encode()))


def read_record(out_dir: Path) -> dict:
    """Read ``checkpoints/run.json`` of a run.

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.

    Returns
    -------
    dict
        The record :func:`start_record` wrote.

    Raises
    ------
    AosimError
        (One line) if there is none, it is unreadable or of another schema.
    """
    path = folder(out_dir) / RECORD
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise AosimError(
            f"{out_dir}: no checkpoint record ({path} is missing): nothing to resume "
            f"(was the run started with run.checkpoint_every > 0?)"
        ) from None
    except (OSError, ValueError) as exc:
        raise AosimError(f"{path}: unreadable checkpoint record ({exc})") from None
    if not isinstance(record, dict) or record.get("schema") != SCHEMA:
        raise AosimError(
            f"{path}: checkpoint record of another format (schema {record.get('schema')!r}, this aosim reads {SCHEMA})"
        )
    return record


@dataclasses.dataclass(frozen=True)
class ResumePoint:
    """Where a resumed run continues: iteration ``iteration`` from the files in ``path``.

    Parameters
    ----------
    path : pathlib.Path
        The checkpoint's folder.
    iteration : int
        The iteration the loop continues at.
    calibration : int
        The calibration length (iterations) of the run as it started.
    """

    path: Path
    iteration: int
    calibration: int


def find_resume(out_dir: Path, manifest, record: dict) -> ResumePoint:
    """Return the newest checkpoint of ``out_dir`` that every process of the run completed.

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.
    manifest : aosim.compose.manifest.Manifest
        The manifest as loaded for the resume, checked against the record.
    record : dict
        The run's record (:func:`read_record`).

    Returns
    -------
    ResumePoint
        Where the resumed run continues.

    Raises
    ------
    AosimError
        (One line) when the manifest or the code differ from the run's or no complete
        checkpoint exists.
    """
    where = folder(out_dir) / RECORD
    if record["manifest_key"] != manifest_key(manifest):
        raise AosimError(
            f"{where}: the manifest differs from the checkpointed run's (content after overrides); "
            f"resume with the same manifest and --set values (recorded: {record['manifest']} "
            f"{' '.join('--set ' + o for o in record['overrides'])})".rstrip()
        )
    if record["code_key"] != code_key(manifest):
        raise AosimError(
            f"{where}: the code differs from the one that wrote the checkpoints (aosim "
            f"{record['aosim_version']}, now {aosim.__version__}, or a changed source file): "
            f"a resumed run would not be the same run"
        )
    found = sorted((int(p.name) for p in folder(out_dir).iterdir() if p.is_dir() and p.name.isdigit()), reverse=True)
    for k in found:
        d = iteration_dir(out_dir, k)
        for js in sorted(d.glob("*.json")):
            try:
                processes = json.loads(js.read_text())["processes"]
            except (OSError, ValueError, KeyError, TypeError):
                continue
            # complete: every process of the placement that wrote it has its two files there
            if all((d / f"{p}.json").is_file() and (d / f"{p}.npz").is_file() for p in processes):
                return ResumePoint(d, k, int(record["calibration"]))
            break
    raise AosimError(
        f"{folder(out_dir)}: no complete checkpoint (one where every process of the run "
        f"wrote its file); nothing to resume"
    )


def discard_after(out_dir: Path, k: int) -> None:
    """Remove the checkpoints after iteration ``k``.

    They are an interrupted attempt's, incomplete: the resumed run writes its own.

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.
    k : int
        The iteration of the checkpoint resumed from.
    """
    for d in folder(out_dir).iterdir():
        if d.is_dir() and d.name.isdigit() and int(d.name) > k:
            shutil.rmtree(d, ignore_errors=True)


def delayed_sources(lockstep) -> dict[tuple[str, str], int]:
    """Return the sources that local stages read with a delay, and the largest such delay.

    Parameters
    ----------
    lockstep : aosim.runtime.lockstep.Lockstep
        This process's lockstep (local stages and their input edges).

    Returns
    -------
    dict of tuple of (str, str) to int
        ``(service, port)`` -> the largest delay d ≥ 1 (iterations) with which a stage of this
        process reads it: at checkpoint K, its frames K − d … K − 1 are still to be read.
    """
    need: dict[tuple[str, str], int] = {}
    for name in lockstep.local:
        for edges in lockstep.inputs[name].values():
            for e in edges:
                if e.delay > 0:
                    need[(e.source, e.port)] = max(need.get((e.source, e.port), 0), int(e.delay))
    return need


# ------------------------------------------------------------------ writing
class CheckpointWriter:
    """Write one process's checkpoints (:meth:`save` after iteration K − 1) and remove its old ones.

    A stage whose :meth:`aosim.Stage.state` returns None cannot be checkpointed: then this process
    writes none (logged once), so the run cannot be resumed, and nothing else changes.

    Parameters
    ----------
    runner : aosim.runtime.scheduler.ProcessRunner
        The process's runner (manifest, local stages, lockstep, inbox, output folder).
    """

    def __init__(self, runner):
        self.runner = runner
        m = runner.m
        self.every = int(m.run.checkpoint_every)
        self.keys = {"manifest_key": manifest_key(m), "code_key": code_key(m)}
        # every process of this placement (one when all stages run here): a checkpoint is complete
        # when each of them wrote its file
        whole = set(runner.local) == {s.name for s in m.services}
        self.processes = [runner.process] if whole else list(m.processes)
        # processes may be apart by up to a window per hop: keep enough of ours that each of the
        # others still has one in common with us
        self.keep = 2 + math.ceil(m.bus.window * len(self.processes) / self.every)
        self.written: list[int] = []
        self.disabled = False
        self.last_seconds = 0.0
        self.last_bytes = 0

    def save(self, K: int) -> None:
        """Write this process's checkpoint K, iteration K − 1 being done here.

        Parameters
        ----------
        K : int
            The checkpoint's iteration (a multiple of ``run.checkpoint_every``).
        """
        if self.disabled:
            return
        t0 = time.perf_counter()
        r = self.runner
        states = {}
        for name in r.local:
            st = r.stages[name].state()
            if st is None:
                self.disabled = True
                r.log(
                    f"[{r.process}] service {name} ({type(r.stages[name]).__name__}) has no state(): "
                    f"no checkpoints are written, the run cannot be resumed"
                )
                return
            states[name] = st
        arrays: dict[str, np.ndarray] = {}
        doc = {
            "schema": SCHEMA,
            **self.keys,
            "run_id": r.run_id,
            "process": r.process,
            "iteration": int(K),
            "processes": self.processes,
            "services": list(r.local),
            "stages": {n: encode(st, arrays, f"stage/{n}") for n, st in states.items()},
            "frames": self._frames(K, arrays),
        }
        d = iteration_dir(r.out_dir, K)
        d.mkdir(parents=True, exist_ok=True)
        _write_atomic(d / f"{r.process}.npz", lambda f: np.savez(f, **arrays))  # type: ignore[arg-type]  # numpy's stub: **kwds may fill allow_pickle
        # the JSON goes last: its presence says the process's checkpoint K is whole
        _write_atomic(d / f"{r.process}.json", lambda f: f.write(json.dumps(doc).encode()))
        self.last_bytes = (d / f"{r.process}.npz").stat().st_size + (d / f"{r.process}.json").stat().st_size
        self.written.append(K)
        while len(self.written) > self.keep:
            self._remove(self.written.pop(0))
        self.last_seconds = time.perf_counter() - t0

    def _frames(self, K: int, arrays: dict) -> list[dict]:
        """Return the frames of iterations K − d … K − 1 that local stages read later (delay d ≥ 1)."""
        r = self.runner
        lockstep, out = r.lockstep, []
        for key, d in sorted(delayed_sources(lockstep).items()):
            wanted = [j for j in range(K - d, K) if j >= 0]
            if not wanted:
                continue
            if lockstep.is_local(key[0]):
                frames = [lockstep.history(key, j) for j in wanted]
            else:
                held = r.inbox.held[key]
                # frames of iterations < K: their producers can finish them without us
                r._wait(lambda: all(j in held for j in wanted))
                frames = [r.inbox.take(key, j) for j in wanted]
            spec_meta = r.plan.specs[key[0]][key[1]].meta
            for f in frames:
                own = {k: v for k, v in f.meta.items() if k not in spec_meta or spec_meta[k] is not v}
                name = f"frame/{key[0]}.{key[1]}/{f.iteration}"
                arrays[name] = np.array(f.array, copy=True)
                out.append(
                    {
                        "source": key[0],
                        "port": key[1],
                        "iteration": int(f.iteration),
                        "time_s": float(f.time_s),
                        "units": f.units,
                        "meta": _plain_meta(own),
                        "array": name,
                    }
                )
        return out

    def _remove(self, k: int) -> None:
        d = iteration_dir(self.runner.out_dir, k)
        for suffix in (".json", ".npz"):  # the marker first: a half-removed checkpoint is incomplete
            (d / f"{self.runner.process}{suffix}").unlink(missing_ok=True)
        try:
            d.rmdir()
        except OSError:
            pass  # another process's files are still there


# ------------------------------------------------------------------ restoring
class Snapshot:
    """Read checkpoint K of a run as one whole: the stage states and frames of every process's file.

    Parameters
    ----------
    path : pathlib.Path
        The checkpoint's folder (``<process>.json`` and ``<process>.npz`` files).

    Raises
    ------
    AosimError
        When the folder holds no checkpoint files.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.docs: list[dict] = []
        self._files: list = []  # open npz files; an array is read when asked for
        self._where: dict[str, int] = {}  # array name -> index in _files
        for js in sorted(self.path.glob("*.json")):
            self.docs.append(json.loads(js.read_text()))
            z = np.load(js.with_suffix(".npz"), allow_pickle=False)
            self._files.append(z)
            self._where.update((name, len(self._files) - 1) for name in z.files)
        self.arrays = self  # decode() reads arrays by name from here
        if not self.docs:
            raise AosimError(f"{self.path}: no checkpoint files")
        self.iteration = int(self.docs[0]["iteration"])
        self.stages = {n: st for doc in self.docs for n, st in doc["stages"].items()}
        self.frames: dict[tuple[str, str], dict[int, dict]] = {}
        for doc in self.docs:
            for f in doc["frames"]:
                self.frames.setdefault((f["source"], f["port"]), {})[int(f["iteration"])] = f

    def __getitem__(self, name: str) -> np.ndarray:
        return self._files[self._where[name]][name]

    def close(self) -> None:
        """Close the open ``.npz`` files."""
        for z in self._files:
            z.close()
        self._files = []

    def stage_state(self, name: str) -> dict:
        """Return a service's saved state.

        Parameters
        ----------
        name : str
            The service's name.

        Returns
        -------
        dict
            What its :meth:`aosim.Stage.state` returned, arrays read back.

        Raises
        ------
        AosimError
            When the checkpoint holds no state of that service.
        """
        if name not in self.stages:
            raise AosimError(f"{self.path}: no saved state of service {name}")
        return decode(self.stages[name], self.arrays)

    def frame(self, key: tuple[str, str], j: int, spec) -> InputFrame:
        """Return a saved in-flight frame.

        Parameters
        ----------
        key : tuple of (str, str)
            The source's ``(service, port)``.
        j : int
            The frame's iteration.
        spec : aosim.stage.PortSpec
            The port's spec in the plan (``Plan.specs``); its ``meta`` is the frames' default
            metadata.

        Returns
        -------
        aosim.stage.InputFrame
            The frame as the reading stage receives it.

        Raises
        ------
        AosimError
            When that frame was not saved.
        """
        try:
            f = self.frames[key][j]
        except KeyError:
            raise AosimError(f"{self.path}: frame {j} of {key[0]}.{key[1]} was not saved") from None
        return InputFrame(
            array=self[f["array"]],
            iteration=j,
            time_s=f["time_s"],
            units=f["units"],
            meta={**spec.meta, **f["meta"]} if f["meta"] else spec.meta,
            producer=key[0],
            port=key[1],
        )


def restore_runner(runner, path: Path, iteration: int) -> None:
    """Put a checkpoint's state back into the runner's stages, lockstep and inbox.

    Call after ``runner.setup()`` and before ``attach``; the runner's loop then starts at
    ``iteration``.

    Parameters
    ----------
    runner : aosim.runtime.scheduler.ProcessRunner
        The process's runner, set up.
    path : pathlib.Path
        The checkpoint's folder.
    iteration : int
        The checkpoint's iteration.

    Raises
    ------
    AosimError
        When the checkpoint is of another iteration, lacks a state or frame, or a stage cannot
        restore its state.
    """
    snap = Snapshot(path)
    try:
        _restore(runner, snap, path, int(iteration))
    finally:
        snap.close()


def _restore(runner, snap: Snapshot, path: Path, K: int) -> None:
    if snap.iteration != K:
        raise AosimError(f"{path}: holds iteration {snap.iteration}, expected {K}")
    for name in runner.local:
        try:
            runner.stages[name].restore(snap.stage_state(name))
        except AosimError:
            raise
        except Exception as exc:
            raise AosimError(
                f"service {name}: could not restore its state from {path}: {type(exc).__name__}: {exc}"
            ) from exc
    lockstep = runner.lockstep
    for key, d in delayed_sources(lockstep).items():
        spec = runner.plan.specs[key[0]][key[1]]
        for j in range(max(K - d, 0), K):
            frame = snap.frame(key, j, spec)
            if lockstep.is_local(key[0]):
                lockstep.record(key, j, frame)
            else:
                runner.inbox.held[key][j] = Held(frame)
    for src in runner.inbox.sources:
        runner.inbox._next_iter[src] = K  # the producers publish from K on
    for c in (*runner.local, *lockstep.all_remote_consumers):
        lockstep.progress[c] = K - 1  # every process finished K − 1 before the checkpoint
    runner.start_iteration = runner.iterations_done = K
