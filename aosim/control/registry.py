"""Where running simulations can be found: one small JSON file per run on this host.

``$AOSIM_RUNTIME_DIR`` (default ``~/.cache/aosim/runs``)/<run_id>.json holds the run name, its bus
endpoints (every participant listens on one), the launcher's pid and the start time. `aosim ps`,
`aosim view` and `aosim.connect` read it; a client on another host passes the endpoints itself.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from aosim.atomic_files import write_json_atomic


def runtime_dir() -> Path:
    return Path(os.environ.get("AOSIM_RUNTIME_DIR") or Path.home() / ".cache" / "aosim" / "runs")


def register(run_id: str, name: str, endpoints: list[str], out_dir, extra: dict | None = None) -> Path:
    path = runtime_dir() / f"{run_id}.json"
    write_json_atomic(path, {"run_id": run_id, "name": name, "endpoints": endpoints, "pid": os.getpid(),
                             "started": time.time(), "out_dir": str(out_dir), **(extra or {})})
    return path


def unregister(run_id: str) -> None:
    try:
        (runtime_dir() / f"{run_id}.json").unlink()
    except FileNotFoundError:
        pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def runs() -> list[dict]:
    """Registered runs whose launcher is still alive (stale entries are removed)."""
    out = []
    d = runtime_dir()
    if not d.exists():
        return out
    for f in sorted(d.glob("*.json")):
        try:
            info = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if not _alive(int(info.get("pid", -1))):
            f.unlink(missing_ok=True)
            continue
        out.append(info)
    return out


def find(run: str) -> dict:
    """The run whose id is ``run``, or the only live run named ``run`` (newest if several)."""
    from aosim.errors import AosimError
    live = runs()
    for info in live:
        if info["run_id"] == run:
            return info
    named = sorted([i for i in live if i["name"] == run], key=lambda i: i["started"])
    if named:
        return named[-1]
    raise AosimError(f"no running simulation {run!r} on this host (running: "
                     f"{', '.join(i['run_id'] for i in live) or 'none'}); pass endpoints to connect elsewhere")
