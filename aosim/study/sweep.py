"""``aosim sweep``: one manifest over a grid of parameter values and seeds, each point × seed a run.

Every run is an ordinary single-process run (:func:`aosim.runtime.launcher.launch`) in its own
directory ``DIR/runs/<key>/`` (``summary.json``, FITS, ``manifest.toml``, ``point.json``, ``log.txt``);
``<key>`` is a hash of the manifest text, the run's overrides and its iteration count, so re-running the
same command finds finished runs (``summary.json`` with status ``completed``) and skips them, and a
changed command never mistakes an old run for one of its own.

Runs go to a local process pool (``jobs`` processes, each one run at a time) or, with ``scheduler``,
to a Dask distributed cluster (``pip install 'aosim[dask]'``): the run's function and its arguments are
sent to a worker, which must see ``DIR`` at the same path (a shared file system) and have aosim
installed. Seeds: seed index ``s`` runs with ``run.seed = <manifest seed> + s``, the same for every point,
so points are compared on the same turbulence (common random numbers) and differ only in what is swept.

Results: ``sweep.json`` (the command, every run with its status and summary, and per point and target
the mean, standard error of the mean over seeds and the values of each figure) and ``sweep.csv`` (one
row per point and target: the swept values, the target, its field position and angle, then
``FIGURE_mean``, ``FIGURE_sem`` for each figure). The standard error is the sample standard deviation
over the seeds (ddof = 1) over √n; with one seed it is empty.

From a script, call :func:`sweep` under ``if __name__ == "__main__":``: the local pool starts its
workers with ``spawn``, which imports the script again in each.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from aosim.atomic_files import write_json_atomic
from aosim.compose.manifest import load_manifest, parse_value
from aosim.errors import AosimError, ManifestError
from aosim.runtime.interrupt import Interrupt

#: figures of each science target that are averaged over seeds
FIGURES = (
    "strehl",
    "strehl_peak",
    "strehl_phase",
    "fwhm_arcsec",
    "ee50_arcsec",
    "ee80_arcsec",
    "residual_rms_nm",
    "residual_tt_removed_rms_nm",
)


@dataclasses.dataclass(frozen=True)
class Task:
    """One run of a sweep: the point (swept values), the seed index and where it writes.

    Parameters
    ----------
    key : str
        12 hex characters of SHA-256 over the manifest text, the overrides and the iterations: the
        run's directory name.
    point : int
        Index of the point in the sweep's Cartesian product.
    values : dict
        Swept key to this point's value.
    seed_index : int
        Seed index ``s``, 0 … seeds − 1.
    seed : int
        The run's seed, the manifest seed plus ``seed_index``.
    overrides : tuple of str
        ``KEY=VALUE`` overrides of the run (common sets, swept values, ``run.seed``).
    iterations : int or None
        Run length (overrides ``run.iterations``), or None.
    dir : str
        The run's directory, ``DIR/runs/<key>``.
    manifest_text : str
        The manifest's text, written to the run's ``manifest.toml``.
    """

    key: str
    point: int
    values: dict
    seed_index: int
    seed: int
    overrides: tuple[str, ...]
    iterations: int | None
    dir: str
    manifest_text: str


def split_values(text: str) -> list[str]:
    """Split ``"1,2,[3,4]"`` at the commas outside brackets and quotes -> ``["1", "2", "[3,4]"]``.

    Parameters
    ----------
    text : str
        Comma-separated values.

    Returns
    -------
    list of str
        The values, stripped, empty ones dropped.
    """
    out, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
            continue
        cur += ch
    out.append(cur.strip())
    return [v for v in out if v != ""]


def parse_over(items: list[str], file: str) -> dict[str, list]:
    """Parse ``--over`` items: ``["lgs.ring_radius_arcsec=250,450"]`` -> ``{"lgs.ring_radius_arcsec": [250, 450]}``.

    Parameters
    ----------
    items : list of str
        ``KEY=V1,V2,...`` items, values in TOML.
    file : str
        The manifest, named in errors.

    Returns
    -------
    dict of str to list
        Swept key to its values, in the order given.

    Raises
    ------
    ManifestError
        For an item without ``=`` or key, a key given twice, or no value.
    """
    over: dict[str, list] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ManifestError(file, item, "--over KEY=V1,V2,... (a dotted key and comma-separated values)")
        if key in over:
            raise ManifestError(file, key, "each key in one --over only")
        values = [parse_value(v) for v in split_values(text)]
        if not values:
            raise ManifestError(file, key, "at least one value after '='")
        over[key] = values
    return over


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return json.dumps(str(v))


def plan(manifest_path, over: dict[str, list], seeds: int, sets=(), iterations=None, out_dir="sweep") -> list[Task]:
    """Every point × seed of the sweep, each validated (a bad value fails here, before any run).

    Parameters
    ----------
    manifest_path : str or Path
        Path of the manifest, or the name of a shipped one (``glao-8m``).
    over : dict of str to list
        Swept key -> values (:func:`parse_over`); points are their Cartesian product, the first
        key slowest.
    seeds : int
        Number of seeds per point (>= 1).
    sets : sequence of str, default ()
        ``--set KEY=VALUE`` overrides common to every run.
    iterations : int, optional
        Run length (overrides ``run.iterations``), or None.
    out_dir : str or Path, default "sweep"
        The sweep's directory.

    Returns
    -------
    list of Task
        One task per point × seed, seeds slowest: every point of the first seed, then of the
        next, so that an interrupted sweep leaves whole seeds (points are in order within each).

    Raises
    ------
    ManifestError
        For ``seeds`` < 1 or any invalid run, naming the key.
    """
    file = str(manifest_path)
    if seeds < 1:
        raise ManifestError(file, "--seeds", f"a number of seeds >= 1, got {seeds}")
    from aosim.compose.catalogue import resolve_manifest

    manifest_path = resolve_manifest(manifest_path)  # a file, or the name of a shipped manifest
    base = load_manifest(manifest_path, list(sets))
    text = Path(manifest_path).read_text()
    keys = list(over)
    points = []
    for combo in itertools.product(*(over[k] for k in keys)):
        values = dict(zip(keys, combo))
        point_sets = [*sets, *(f"{k}={_toml(v)}" for k, v in values.items())]
        load_manifest(  # each point validated once, before any run starts
            manifest_path,
            [*point_sets, *([f"run.iterations={int(iterations)}"] if iterations is not None else [])],
        )
        points.append((values, point_sets))
    tasks = []
    # Seeds slowest: a sweep stopped part-way leaves whole seeds, every point of each, which is what
    # paired comparisons between points need (the same turbulence at every point).
    for s in range(seeds):
        seed = base.run.seed + s
        for p, (values, point_sets) in enumerate(points):
            overrides = tuple([*point_sets, f"run.seed={seed}"])
            h = hashlib.sha256(json.dumps([text, overrides, iterations]).encode()).hexdigest()[:12]
            tasks.append(Task(h, p, values, s, seed, overrides, iterations, str(Path(out_dir) / "runs" / h), text))
    return tasks


def finished(task: Task) -> dict | None:
    """Return the summary of a task's completed run, or None.

    Parameters
    ----------
    task : Task
        The run to look for.

    Returns
    -------
    dict or None
        Its ``summary.json`` when that says status ``completed``; None otherwise (or unreadable).
    """
    try:
        summary = json.loads((Path(task.dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return summary if summary.get("run", {}).get("status") == "completed" else None


def run_task(task: Task) -> dict:
    """Run one task (in a pool or Dask worker).

    A run that an earlier invocation left unfinished (killed, stopped, failed) continues from its
    newest complete checkpoint when it has one (``--set run.checkpoint_every=N``; docs/checkpoint.md):
    the same bits as a run never interrupted. Without a usable checkpoint (none written yet, another
    code version) it runs again from the start, and ``log.txt`` says why.

    Parameters
    ----------
    task : Task
        The run; it writes ``manifest.toml``, ``point.json`` and ``log.txt`` into ``task.dir``.

    Returns
    -------
    dict
        ``key``, ``status``, ``error`` (str or None) and ``summary`` (dict or None).
    """
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from aosim.runtime.launcher import launch

    out = Path(task.dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "manifest.toml"
    manifest.write_text(task.manifest_text)
    write_json_atomic(
        out / "point.json",
        {
            "values": task.values,
            "seed": task.seed,
            "seed_index": task.seed_index,
            "overrides": list(task.overrides),
            "iterations": task.iterations,
        },
    )
    with open(out / "log.txt", "a") as log:

        def run(resume: bool):
            return launch(
                manifest,
                out,
                overrides=list(task.overrides),
                iterations=task.iterations,
                single_process=True,
                progress=False,
                log=lambda m: print(m, file=log, flush=True),
                resume=resume,
            )

        try:
            res = None
            if (out / "checkpoints" / "run.json").is_file():
                try:
                    res = run(resume=True)
                except AosimError as exc:  # no complete checkpoint, another code: from the start
                    print(f"cannot resume ({exc}); running from the start", file=log, flush=True)
            if res is None:
                res = run(resume=False)
            return {"key": task.key, "status": res.status, "error": res.error, "summary": res.summary}
        except AosimError as exc:
            print(f"error: {exc}", file=log)
            return {"key": task.key, "status": "failed", "error": str(exc), "summary": None}


class SweepProgress:
    """One progress line for the whole sweep: runs done, running, failed, elapsed and ETA.

    The ETA is the remaining runs at the rate this invocation's runs have finished, ``jobs`` at a
    time.

    Parameters
    ----------
    total : int
        Runs in the sweep.
    skipped : int
        Runs already finished before this invocation.
    jobs : int
        Runs at a time.
    stream : file-like, default sys.stderr
        Where the line goes; on a terminal it is redrawn in place.
    enabled : bool, default True
        Write nothing when False.
    """

    def __init__(self, total: int, skipped: int, jobs: int, stream=sys.stderr, enabled: bool = True):
        self.total, self.skipped, self.jobs, self.stream, self.enabled = total, skipped, jobs, stream, enabled
        self.done = self.failed = self.stopped = 0
        self.t0 = time.monotonic()
        self.tty = getattr(stream, "isatty", lambda: False)()

    def line(self) -> str:
        """Return the progress line.

        Returns
        -------
        str
            Runs done (skipped, failed), running, elapsed and ETA.
        """
        elapsed = time.monotonic() - self.t0
        todo = self.total - self.skipped - self.done - self.failed - self.stopped
        ran = self.done + self.failed + self.stopped
        # the first results of a pool arrive together: until `jobs` runs are back, each took ~elapsed
        per_slot = elapsed / ran * min(ran, self.jobs) if ran else None
        eta = "?" if per_slot is None else _hms(per_slot * todo / self.jobs)
        return (
            f"[sweep] {self.skipped + self.done}/{self.total} runs done ({self.skipped} skipped, "
            f"{self.failed} failed{f', {self.stopped} stopped' if self.stopped else ''}), "
            f"{min(todo, self.jobs)} running, {_hms(elapsed)} elapsed, ETA {eta}"
        )

    def update(self, status: str | None = None) -> None:
        """Count one finished run and write the line.

        Parameters
        ----------
        status : str, optional
            The run's status (``"completed"`` or a failure); None writes the line only.
        """
        if status == "completed":
            self.done += 1
        elif status == "stopped":  # by a signal: the same command continues it
            self.stopped += 1
        elif status is not None:
            self.failed += 1
        if self.enabled:
            self.stream.write(("\r" if self.tty else "") + self.line() + ("" if self.tty else "\n"))
            self.stream.flush()

    def close(self) -> None:
        """End the line on a terminal."""
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s // 60 % 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _ignore_stop_signals() -> None:
    """Pool worker initializer: SIGINT/SIGTERM do nothing between runs.

    During a run, the run's own handler (aosim.runtime.interrupt) stops it at an iteration boundary
    and writes its files; an idle worker that died of the signal would break the pool, and the
    executor would then kill the workers still running.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _execute_local(tasks: list[Task], jobs: int, on_result: Callable[[dict], None], stop: threading.Event) -> None:
    """Run the tasks here (``jobs`` = 1) or on a pool of ``jobs`` processes, until done or ``stop``.

    A stop request (SIGINT/SIGTERM to this process) starts no further run and stops the running
    ones, which keep their files and checkpoints: the same command continues the sweep.
    """
    if jobs == 1:
        for t in tasks:
            if stop.is_set():
                return
            on_result(run_task(t))  # the run's handler shares `stop`: a signal stops the run too
        return
    import concurrent.futures as cf
    import multiprocessing

    # spawn: every run starts in a fresh interpreter (no inherited Zenoh session or threads)
    ctx = multiprocessing.get_context("spawn")
    todo = iter(tasks)
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_ignore_stop_signals) as pool:
        # `jobs` runs submitted at a time: the executor hands a submitted task to a worker's queue at
        # once, past cancelling, so a stop could not keep queued runs from starting
        running = {pool.submit(run_task, t) for t in itertools.islice(todo, jobs)}
        forwarded = False
        while running:
            done, running = cf.wait(running, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for f in done:
                on_result(f.result())
                if not stop.is_set() and (following := next(todo, None)) is not None:
                    running.add(pool.submit(run_task, following))
            if stop.is_set() and not forwarded:
                # a signal sent to this process alone (kill, a scheduler) reaches the running runs
                # here; a terminal's Ctrl-C reached them already, and a second one does no harm
                for child in multiprocessing.active_children():
                    if child.pid is not None:
                        os.kill(child.pid, signal.SIGINT)
                forwarded = True


def _execute_dask(tasks: list[Task], scheduler: str, on_result: Callable[[dict], None], stop: threading.Event) -> None:
    """Run the tasks on a Dask distributed cluster until done or ``stop``.

    A stop cancels the runs not started; Dask cannot interrupt a run in progress on a worker, which
    finishes there (its result is not collected: the next invocation finds it finished and skips it).
    """
    try:
        from distributed import Client
    except ImportError:
        raise AosimError("--scheduler needs Dask distributed: pip install 'aosim[dask]'") from None
    with Client(scheduler) as client:
        futures = client.map(run_task, tasks, pure=False, key=[f"aosim-run-{t.key}" for t in tasks])
        pending = list(futures)
        while pending:
            if stop.is_set():
                client.cancel(pending)
                return
            still = []
            for f in pending:
                if f.done():
                    on_result(f.result())
                else:
                    still.append(f)
            pending = still
            if pending:
                time.sleep(0.5)


def sweep(
    manifest_path,
    over: dict[str, list],
    seeds: int,
    out_dir,
    jobs: int = 1,
    sets=(),
    iterations=None,
    scheduler: str | None = None,
    progress: bool = True,
) -> dict:
    """Run (or resume) a sweep; write and return the ``sweep.json`` document.

    Parameters
    ----------
    manifest_path : str or Path
        Path of the manifest, or the name of a shipped one.
    over : dict of str to list
        Swept key -> values (:func:`parse_over`).
    seeds : int
        Number of seeds per point (>= 1).
    out_dir : str or Path
        The sweep's directory.
    jobs : int, default 1
        Local processes, each one run at a time.
    sets : sequence of str, default ()
        ``--set KEY=VALUE`` overrides common to every run.
    iterations : int, optional
        Run length (overrides ``run.iterations``), or None.
    scheduler : str, optional
        Address of a Dask distributed scheduler; the runs go there instead of a local pool.
    progress : bool, default True
        Show the progress line (on stderr).

    Returns
    -------
    dict
        The ``sweep.json`` document (:func:`collect`).
    """
    out_dir = Path(out_dir)
    tasks = plan(manifest_path, over, seeds, sets, iterations, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {
        t.key: {"key": t.key, "status": "completed", "error": None, "summary": s, "skipped": True}
        for t in tasks
        if (s := finished(t)) is not None
    }
    todo = [t for t in tasks if t.key not in results]
    bar = SweepProgress(len(tasks), len(results), max(1, jobs), enabled=progress)
    bar.update()

    def on_result(r):
        results[r["key"]] = r
        bar.update(r["status"])

    intr = Interrupt()
    try:
        with intr:
            if scheduler:
                _execute_dask(todo, scheduler, on_result, intr.event)
            else:
                _execute_local(todo, max(1, jobs), on_result, intr.event)
    finally:
        bar.close()
        doc = collect(manifest_path, over, seeds, sets, iterations, tasks, results)
        doc["stopped"] = intr.event.is_set()
        write_outputs(out_dir, doc)
    return doc


def _stats(values: list) -> dict:
    vals = [float(v) for v in values if v is not None]
    n = len(vals)
    mean = sum(vals) / n if n else None
    sem = (
        math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) / math.sqrt(n) if n > 1 and mean is not None else None
    )  # (mean is a number whenever n > 1)
    return {"mean": mean, "sem": sem, "n": n, "values": vals}


def collect(manifest_path, over, seeds, sets, iterations, tasks: list[Task], results: dict) -> dict:
    """Build the sweep.json document from the tasks and whatever results exist.

    Parameters
    ----------
    manifest_path : str or Path
        The manifest, as given.
    over : dict of str to list
        Swept key -> values.
    seeds : int
        Number of seeds per point.
    sets : sequence of str
        Overrides common to every run.
    iterations : int or None
        Run length, or None.
    tasks : list of Task
        Every run of the sweep (:func:`plan`).
    results : dict
        Task key to ``run_task``'s result; a task without one is ``"not run"``.

    Returns
    -------
    dict
        The command, every run with its status and summary, and per point and target the mean,
        standard error of the mean over seeds (ddof = 1, over √n; None with one seed) and values
        of each figure.
    """
    runs: list[dict] = []
    points: dict[int, dict] = {}
    for t in sorted(tasks, key=lambda t: (t.point, t.seed_index)):
        r = results.get(t.key, {"status": "not run", "error": None, "summary": None})
        runs.append(
            {
                "point": t.point,
                "values": t.values,
                "seed": t.seed,
                "seed_index": t.seed_index,
                "dir": os.path.relpath(t.dir, Path(t.dir).parent.parent),
                "status": r["status"],
                "error": r.get("error"),
                "skipped": bool(r.get("skipped")),
                "summary": r["summary"],
            }
        )
        points.setdefault(t.point, {"point": t.point, "values": t.values, "runs": []})["runs"].append(runs[-1])
    for p in points.values():
        done = [r["summary"] for r in p.pop("runs") if r["status"] == "completed" and r["summary"]]
        p["n_seeds"] = len(done)
        science = {}
        for name in (done[0].get("science") or {}) if done else ():
            first = done[0]["science"][name]
            entry = {
                "position_arcsec": first["position_arcsec"],
                "wavelength_m": first["wavelength_m"],
                "field_angle_arcsec": math.hypot(*first["position_arcsec"]),
            }
            for fig in FIGURES:
                entry[fig] = _stats([s["science"][name].get(fig) for s in done if name in s.get("science", {})])
            science[name] = entry
        p["science"] = science
        p["iteration_ms_median"] = _stats([s["timing"].get("iteration_ms_median") for s in done])
    return {
        "manifest": str(manifest_path),
        "over": over,
        "seeds": seeds,
        "set": list(sets),
        "iterations": iterations,
        "n_runs": len(tasks),
        "n_completed": sum(r["status"] == "completed" for r in runs),
        "points": list(points.values()),
        "runs": runs,
    }


def write_outputs(out_dir: Path, doc: dict) -> None:
    """Write ``sweep.json`` and ``sweep.csv`` (atomically: write, then rename).

    Parameters
    ----------
    out_dir : Path
        The sweep's directory.
    doc : dict
        The ``sweep.json`` document (:func:`collect`).
    """
    write_json_atomic(out_dir / "sweep.json", doc)
    keys = list(doc["over"])
    header = [*keys, "target", "x_arcsec", "y_arcsec", "field_angle_arcsec", "wavelength_m", "n_seeds"]
    header += [f"{f}_{s}" for f in FIGURES for s in ("mean", "sem")]
    tmp = out_dir / ".sweep.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for p in doc["points"]:
            for name, t in p["science"].items():
                row = [_toml(p["values"][k]) if isinstance(p["values"][k], list) else p["values"][k] for k in keys]
                row += [name, *t["position_arcsec"], t["field_angle_arcsec"], t["wavelength_m"], p["n_seeds"]]
                row += [("" if t[f][s] is None else t[f][s]) for f in FIGURES for s in ("mean", "sem")]
                w.writerow(row)
    os.replace(tmp, out_dir / "sweep.csv")
