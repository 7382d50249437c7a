"""`aosim up`: start every process of this host, watch them, collect the summary.

Ctrl-C (SIGINT) asks every process to stop at the next iteration boundary; each writes its outputs
and reports; stragglers are terminated after a grace period. A service that fails stops the run
within seconds with a message naming it. No process outlives the launcher.
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from aosim.errors import AosimError, ServiceFailed
from aosim.transport.lane import remove_segments, segment_name
from aosim.transport.bus import Bus, free_ports, unpack_msg
from aosim.control.queryables import answer, attach_control, pack
from aosim.compose.manifest import load_manifest
from aosim.compose.plausibility import check_run
from aosim.control.registry import (create_trust, participant_session_trust, register, remove_trust,
                                    unregister)
from aosim.transport.member import Member
from aosim.runtime.progress import Progress
from aosim.control.run_status import RunStatus
from aosim.runtime.stamps import Completion
from aosim.runtime.timing import Durations
from aosim.runtime.scheduler import ProcessRunner
from aosim.transport.session_plan import host_tls, plan, this_host, used_hosts
from aosim.atomic_files import write_json_atomic
from aosim.runtime.summary import build_summary

GRACE_S = 10.0
STAMPS_RING = 1 << 12   # stamp batches held between two reads (~80 s of scao-8m's five processes)
STATUS_PUSH_S = 0.1     # how often the run's status goes out to the clients that follow it (run_status.py)


@dataclasses.dataclass
class RunResult:
    status: str          # completed | stopped | failed
    summary: dict
    out_dir: Path
    error: str | None = None


def launch(manifest_path, out_dir, overrides=(), iterations=None, single_process=False, host=None,
           run_id=None, progress=True, log=None, credential=None, allow_implausible=False) -> RunResult:
    """Run a manifest; returns when the run has completed, stopped or failed. ``credential``: a
    credential file for the run's bus (docs/security.md; a new one is made when None)."""
    overrides = list(overrides)
    if iterations is not None:
        overrides.append(f"run.iterations={int(iterations)}")
    manifest = load_manifest(manifest_path, overrides)
    check_run(manifest, allow_implausible, out_dir)   # refused before anything starts (plausibility.py)
    run_id = run_id or default_run_id(manifest)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    if manifest.bus.auth and credential is None and len(used_hosts(manifest)) > 1 and not single_process:
        raise AosimError(f"{manifest.path}: bus.auth: services span hosts, so every host's launcher needs the "
                         f"same credential: pass --credential FILE (make one with `aosim credential FILE`)")
    if single_process:
        return _run_single(manifest, run_id, out_dir, progress, log, credential)
    return _run_distributed(manifest, manifest_path, overrides, run_id, out_dir, host, progress, log, credential)


def _trust_files(manifest, run_id, host, credential) -> dict | None:
    """This host's credential files of the run (registry.create_trust), None with ``bus.auth = false``."""
    return create_trust(run_id, host, credential) if manifest.bus.auth else None


def _trust_registration(files: dict | None) -> dict:
    return {"auth": files is not None, "client_credential": files["client"] if files else None}


def default_run_id(manifest) -> str:
    """``name-xxxxxx`` on one host, so two runs of one manifest never share bus keys or segments;
    the bare name when services span hosts (every host's launcher must derive the same id)."""
    if len(used_hosts(manifest)) > 1:
        return manifest.run.name
    return f"{manifest.run.name}-{secrets.token_hex(3)}"


class _Interrupt:
    """SIGINT/SIGTERM handler that sets an event (restored afterwards)."""

    def __init__(self):
        self.event = threading.Event()
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, lambda *_: self.event.set())
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _run_single(manifest, run_id, out_dir, progress, log, credential=None) -> RunResult:
    runner = ProcessRunner(manifest, [s.name for s in manifest.services], run_id, out_dir, log=log)
    host = used_hosts(manifest)[0]
    endpoint = (f"{'tls' if manifest.bus.tls else 'tcp'}/{manifest.bus.listen_address}:"
                f"{free_ports(1, manifest.bus.listen_address)[0]}")
    files = _trust_files(manifest, run_id, host, credential)
    try:
        bus = Bus(run_id, [endpoint], [], shm=manifest.bus.shm, shm_pool_bytes=manifest.bus.shm_pool_mib << 20,
                  lease_ms=manifest.bus.lease_ms, trust=participant_session_trust(files, host_tls(manifest, host)))
    except BaseException:
        unregister(run_id)
        raise
    register(run_id, manifest.run.name, [endpoint], out_dir, {"placement": "single-process",
                                                              **_trust_registration(files)})
    bar = Progress(manifest.run.name, manifest.run.iterations + manifest.calibration, enabled=progress,
                   calibration=manifest.calibration)
    iteration_ms = Durations()     # loop iterations (not calibration), wall ms
    previous = {"t": 0.0}          # when the last iteration ended (or the loop started)
    t_start = time.perf_counter()
    status, error, results = "completed", None, {}
    with _Interrupt() as intr:
        def on_iteration(k):
            t = time.perf_counter()
            if k >= manifest.calibration:
                iteration_ms.add((t - previous["t"]) * 1e3)
            previous["t"] = t
            bar.update(k + 1)
            if intr.event.is_set():
                runner.request_stop()
        try:
            runner.setup()
            runner.attach(bus, progress=False)
            attach_control(runner, bus, manifest, out_dir, log, serve_run_status=True)   # runner.control
            previous["t"] = time.perf_counter()
            results = runner.run(on_iteration=on_iteration)
            status = next(iter(results.values()))["status"] if results else "completed"
        except AosimError as exc:
            status, error = "failed", str(exc)
            log(f"run failed: {error}")
            try:
                results = runner.finish("failed")
            except Exception as fexc:
                log(f"could not write partial outputs: {fexc}")
        finally:
            runner.close()
            bar.close()
            bus.close()
            unregister(run_id)
    summary = build_summary(manifest, run_id, results, iteration_ms, status, "single-process",
                            time.perf_counter() - t_start, error)
    write_json_atomic(out_dir / "summary.json", summary)
    return RunResult(status, summary, out_dir, error)


def _run_distributed(manifest, manifest_path, overrides, run_id, out_dir, host, progress, log,  # noqa: C901 (known: issue #18 item 5 breaks it up)
                     credential=None) -> RunResult:
    host = this_host(manifest, host)
    participants = plan(manifest)
    me = f"launcher-{host}"
    primary = used_hosts(manifest)[0] == host
    local_processes = [p for p in manifest.processes if manifest.process_host(p) == host]
    all_processes = list(manifest.processes)
    results: dict = {}
    errors: list[str] = []
    done: set[str] = set()
    n = manifest.run.iterations + manifest.calibration
    completion = Completion(all_processes, first_timed=manifest.calibration, total=n)
    lock = threading.Lock()
    run_status = RunStatus(manifest.processes, manifest.calibration, n)
    lost: set[str] = set()
    progress_lock = threading.Lock()   # the main thread and status queries both drain the stamps ring
    stop_reason = {"reason": None}

    def on_event(msg):
        with lock:
            if msg.get("type") in ("final", "error"):
                results.update(msg.get("results") or {})
            if msg.get("type") == "error":
                errors.append(f"{msg.get('process')}: {msg.get('message')}")
            if msg.get("type") == "done":
                done.add(msg.get("process"))

    def on_lost(name):
        with lock:
            lost.add(name)
            if name not in done and not any(e.startswith(f"{name}:") for e in errors):
                errors.append(f"{name}: vanished from the bus before finishing (crashed or cut off)")

    def setup_errors(elapsed_s: float) -> None:
        # start-up: a participant still setting up is an error only when gone or silent (member.py),
        # or when the manifest bounds the wait (run.start_timeout_s)
        found = member.setup_problems(manifest.run.setup_silence_s)
        limit = manifest.run.start_timeout_s
        if limit is not None and elapsed_s >= limit:
            found.append(("start-up", f"not finished within run.start_timeout_s = {limit:g} s ({manifest.path}); "
                                      f"still setting up: {member.waiting_summary()}"))
        with lock:
            new = [f"{name}: {what}" for name, what in found if not any(e.startswith(f"{name}:") for e in errors)]
            errors.extend(new)
        for e in new:   # now, not only in the final line: the run takes a while to stop
            log(f"start-up failed: {e}")

    trust_files = _trust_files(manifest, run_id, host, credential)
    tls = host_tls(manifest, host)
    try:
        member = Member(run_id, me, participants, manifest.bus, on_event=on_event, on_lost=on_lost,
                        on_stop=lambda reason: stop_reason.__setitem__("reason", reason),
                        trust=participant_session_trust(trust_files, tls))
    except BaseException:
        unregister(run_id) if primary else remove_trust(run_id, host)
        raise
    # each process sends its iterations' finish times every 0.1 s (stamps.py): read them every 50 ms
    drain_stamps = member.bus.subscribe_polled(STAMPS_RING, "stamps", "*")

    def take_progress():
        with progress_lock:
            for data in drain_stamps():
                msg = unpack_msg(data) or {}
                p = completion.add(msg)
                if p is not None and msg["t"] and isinstance(msg["t"][0], float):
                    run_status.started(p, msg["k0"], msg["t"][0])

    def current_status() -> list[dict]:
        # one status for the whole run, from what this launcher follows anyway (see run_status.py)
        take_progress()
        with member.lock:
            ready = set(member.ready)
        with lock:
            alive = [p for p in manifest.processes if p in ready and p not in done and p not in lost]
        with progress_lock:
            return run_status.snapshot(alive, completion.last_k)

    def run_status_reply(req):
        if req["verb"] != "status":
            raise AosimError(f"unknown verb {req['verb']!r} on _status: expected status")
        return current_status()

    status_pub, push_failures = None, [0]

    def push_status() -> None:
        # while a client follows the run's status (Simulation.status polling), one put every
        # STATUS_PUSH_S serves every such client, and no query wakes this process
        try:
            if status_pub.matching_status.matching:
                status_pub.put(pack({"ok": True, "result": current_status()}))
        except Exception as exc:   # a client that finds no fresh push asks ctl/_status instead
            push_failures[0] += 1
            if push_failures[0] == 1:
                log(f"status push failed (clients will query instead): {type(exc).__name__}: {exc}")
    if primary:
        def on_state(data):
            with progress_lock:
                run_status.on_state(unpack_msg(data) or {})
        member.bus.subscribe(on_state, "ctlstate", "*")
        status_key = member.bus.key("ctl", "_status")
        member.bus.session.declare_queryable(status_key, lambda q: answer(q, status_key, run_status_reply))
        status_pub = member.bus.best_effort_publisher("status")
        register(run_id, manifest.run.name, [p.endpoint for p in participants], out_dir,
                 {"placement": "distributed", **_trust_registration(trust_files)})
    children: dict[str, subprocess.Popen] = {}
    t_start = time.perf_counter()
    bar = Progress(manifest.run.name, n, enabled=progress, calibration=manifest.calibration)
    status = "completed"
    env = dict(os.environ)
    env.setdefault("MALLOC_ARENA_MAX", "2")
    try:
        for p in local_processes:
            cfg = {"manifest": str(manifest_path), "overrides": overrides, "process": p, "run_id": run_id,
                   "out_dir": str(out_dir), "calibration": manifest.calibration, "participants": [dataclasses.asdict(x) for x in participants],
                   # so the worker joins the bus (and heartbeats) before it loads the manifest
                   "bus": dataclasses.asdict(manifest.bus), "setup_silence_s": manifest.run.setup_silence_s,
                   # paths of owner-only files, never the passwords themselves (argv is public)
                   "trust": trust_files, "tls": dataclasses.asdict(tls) if tls else None}
            # own session: a terminal Ctrl-C reaches the launcher only, which stops everyone in order
            children[p] = subprocess.Popen([sys.executable, "-m", "aosim.runtime.worker", json.dumps(cfg)],
                                           start_new_session=True, env=env)
        member.announce_ready()
        with _Interrupt() as intr:
            stopping_since = None
            next_push = 0.0
            starting = True      # until every participant is ready (or done)
            while True:
                time.sleep(0.05)
                take_progress()
                if status_pub is not None and time.monotonic() >= next_push:
                    next_push = time.monotonic() + STATUS_PUSH_S
                    push_status()
                with progress_lock:
                    k_min = completion.done_through()
                with lock:
                    finished = set(all_processes) <= done
                    failed = bool(errors)
                if starting and stopping_since is None:
                    waiting = member.setting_up()
                    if waiting:
                        setup_errors(time.perf_counter() - t_start)
                        bar.setup([(w, member.last_phase(w)) for w in waiting],
                                  len(participants) - len(waiting), len(participants))
                    else:
                        starting = False
                        bar.setup_done(len(participants))
                if not starting:
                    bar.update(k_min + 1)
                for p, child in children.items():
                    rc = child.poll()
                    if rc is not None and rc != 0 and p not in done:
                        in_setup = p in member.setting_up()
                        with lock:
                            if not any(e.startswith(f"{p}:") for e in errors):
                                errors.append(f"{p}: {'gone during set-up: ' if in_setup else ''}process exited with "
                                              f"{'signal ' + str(-rc) if rc < 0 else 'code ' + str(rc)}"
                                              f" (services {', '.join(manifest.processes[p])})"
                                              + (f"; last phase: {member.last_phase(p)}" if in_setup else ""))
                if finished and all(c.poll() is not None for c in children.values()):
                    break
                if (failed or intr.event.is_set() or stop_reason["reason"]) and stopping_since is None:
                    stopping_since = time.monotonic()
                    status = "failed" if failed else "stopped"
                    member.request_stop("failure" if failed else "interrupted")
                    for child in children.values():
                        if child.poll() is None:
                            child.send_signal(signal.SIGTERM)
                if stopping_since is not None:
                    if all(c.poll() is not None for c in children.values()) and (
                            finished or time.monotonic() - stopping_since > 2.0):
                        break
                    if time.monotonic() - stopping_since > GRACE_S:
                        for child in children.values():
                            if child.poll() is None:
                                child.kill()
                        break
    finally:
        bar.close()
        for child in children.values():
            if child.poll() is None:
                child.kill()
            child.wait()
        try:
            take_progress()      # the last iterations' reports
        except Exception:
            pass
        try:
            member.event("done")   # so other hosts' launchers do not take our leaving for a crash
        finally:
            member.close()
            if primary:
                unregister(run_id)
            else:
                remove_trust(run_id, host)
        remove_segments(lane_segments(manifest, run_id))
    if errors:
        status = "failed"
    elif status == "completed" and any(r.get("status") == "stopped" for r in results.values()):
        status = "stopped"   # stopped through the control plane
    error = "; ".join(errors) if errors else None
    if error:
        log(f"run failed: {error}")
    placement = "; ".join(f"{p}@{manifest.process_host(p)}: {'+'.join(s)}" for p, s in manifest.processes.items())
    summary = build_summary(manifest, run_id, results, completion.iteration_ms, status, placement,
                            time.perf_counter() - t_start, error)
    if primary:
        write_json_atomic(out_dir / "summary.json", summary)
    return RunResult(status, summary, out_dir, error)


def lane_segments(manifest, run_id: str) -> list[str]:
    """Names of every zero-copy segment this run may create (to clean up after a crash)."""
    return [segment_name(run_id, s.name, port) for s in manifest.services for port in s.cls.outputs]


def raise_for_status(result: RunResult) -> None:
    if result.status == "failed":
        raise ServiceFailed(result.error or "run failed")
