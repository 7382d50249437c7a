"""When the launcher dies (kill -9, OOM killer, a closed terminal): the workers finish the job.

Every worker watches the liveliness token of its host's launcher (``alive/launcher-<host>``, as it
watches every participant's: member.py). A launcher that leaves normally says "done" first; one
whose token vanishes without it is gone, and the worker then stops like on Ctrl-C (at the next
iteration boundary, or at once while setting up: interrupt.py), writes its outputs (FITS, sink
files: each stage's ``finish``) and, because nobody else will:

* adds its results to ``<out>/.partial/<process>.json``, and
* on the run's primary host, rewrites ``<out>/summary.json`` from every result there, under a file
  lock, with ``status = "interrupted"`` and an ``error`` naming the launcher; the workers finish
  one after another, so the last one leaves the summary of everyone who could still write, and a
  worker that could not (itself killed, stopped) is listed as "missing";
* removes the run's registration (control/registry.py) or, on another host, that host's
  credential files.

The summary has no iteration times: those were the launcher's (stamps.py).
"""

from __future__ import annotations

import fcntl
import json
import time
from pathlib import Path

from aosim.atomic_files import write_json_atomic
from aosim.control.registry import remove_trust, unregister
from aosim.transport.session_plan import used_hosts

PARTIAL_DIR = ".partial"
STATUS = "interrupted"


def clear(out_dir: Path) -> None:
    """Remove an earlier launcher-less ending's results from ``out_dir``.

    A new or resumed run's launcher is there again and writes the summary itself.

    Parameters
    ----------
    out_dir : pathlib.Path
        The run's output folder.
    """
    import shutil

    shutil.rmtree(Path(out_dir) / PARTIAL_DIR, ignore_errors=True)


def launcher_name(host: str) -> str:
    """Return the participant name of ``host``'s launcher (session_plan.plan).

    Parameters
    ----------
    host : str
        The host's name in the manifest.

    Returns
    -------
    str
        ``launcher-<host>``.
    """
    return f"launcher-{host}"


def placement(manifest) -> str:
    """Return the summary's placement line, as the launcher writes it.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.

    Returns
    -------
    str
        ``process@host: service+service`` per process, joined by ``"; "``.
    """
    return "; ".join(f"{p}@{manifest.process_host(p)}: {'+'.join(s)}" for p, s in manifest.processes.items())


def record(
    manifest,
    plan,
    run_id: str,
    out_dir: Path,
    process: str,
    host: str,
    results: dict,
    wall_s: float,
    error: str | None = None,
) -> Path | None:
    """Write this process's results and, on the primary host, the partial summary.

    The results go beside the outputs; the summary holds every process that wrote its results so
    far. Then the run's registration (primary host) or this host's credential files are removed.

    Parameters
    ----------
    manifest : aosim.compose.manifest.Manifest
        The run's manifest.
    plan : aosim.compose.plan.Plan
        The run's plan.
    run_id : str
        The run's bus id.
    out_dir : pathlib.Path
        The run's output folder.
    process : str
        This worker's process.
    host : str
        This host's name.
    results : dict
        This process's results (``ProcessRunner.finish``).
    wall_s : float
        Seconds since this worker started (the launcher's start time died with it).
    error : str, optional
        This process's own failure, if it failed while stopping.

    Returns
    -------
    pathlib.Path or None
        The summary's path; None on another host.
    """
    from aosim.runtime.summary import _plain, build_summary  # numpy: not on the worker's start-up path
    from aosim.runtime.timing import Durations

    out_dir = Path(out_dir)
    parts = out_dir / PARTIAL_DIR
    write_json_atomic(
        parts / f"{process}.json",
        {"process": process, "results": _plain(results), "error": error, "written": time.time(), "wall_s": wall_s},
    )
    if used_hosts(manifest)[0] != host:
        remove_trust(run_id, host)
        return None
    summary_path = out_dir / "summary.json"
    with open(parts / "lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one merge at a time; released when closed
        merged: dict = {}
        reported: list = []
        errors: list[str] = []
        wall = wall_s
        for f in sorted(parts.glob("*.json")):
            try:
                part = json.loads(f.read_text())
            except (OSError, ValueError):
                continue
            merged.update(part.get("results") or {})
            reported.append(part.get("process"))
            wall = max(wall, float(part.get("wall_s") or 0.0))
            if part.get("error"):
                errors.append(f"{part.get('process')}: {part['error']}")
        missing = [p for p in manifest.processes if p not in reported]
        text = (
            f"the launcher ({launcher_name(host)}) vanished before the run ended; outputs written by "
            f"{', '.join(reported)}"
            + (f"; not heard from: {', '.join(missing)}" if missing else "")
            + "".join(f"; {e}" for e in errors)
        )
        summary = build_summary(manifest, plan, run_id, merged, Durations(), STATUS, placement(manifest), wall, text)
        summary["run"]["reported_by"] = reported
        write_json_atomic(summary_path, summary)
    unregister(run_id)
    return summary_path
