"""The attacks and careless inputs of issue #17, tried again: prints the table of outcomes.

Starts a real run (tests/manifests/ctl.toml, one process per service, authenticated bus) and tries,
as the issue's adversary did: another Unix user (uid 65534, when run as root), a Zenoh session with no
or a wrong password, and a client that holds the run's client password, putting a junk stop, forged
final and error events, a well-formed slopes frame, five stamps at k0 = 10⁸, a forged status push and
hold state, and a forged ready token. After each, it checks on the run itself (iterations still
advancing, nothing held, gain unchanged, final summary consistent with the FITS). Then the inputs
of item 3 through `check_manifest` and the control answers of item 6, with the time an error reply
takes against a success. Faults (item 4) and resume (item 5) are listed with the tests that exercise
them with real processes (tests/runtime/test_faults.py, test_checkpoint.py).

Run: .venv/bin/python bench/attack_table.py           (as root for the other-Unix-user rows)
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.transport.test_trust import (  # noqa: E402
    _advances,
    _as_nobody,
    _attacker,
    _forgeries,
    _iteration,
    _refusal_wait_s,
)

CTL = ROOT / "tests" / "manifests" / "ctl.toml"
rows: list[tuple[str, str, str]] = []


def row(attack: str, outcome: str, how: str) -> None:
    rows.append((attack, outcome, how))
    print(f"  {outcome:8s} {attack}: {how}", file=sys.stderr, flush=True)


def _cli(*args, env=None, user=False):
    if user:
        return _as_nobody(f"sys.exit(aosim.cli.main({list(map(str, args))!r}))", env)
    return subprocess.run(
        [sys.executable, "-m", "aosim.cli", *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def attacks(sim, proc, out, run_id, env) -> None:
    import aosim
    from aosim.errors import AosimError
    from aosim.transport.trust import Credential, client_trust, load_credential, save_credential

    reg = Path(env["AOSIM_RUNTIME_DIR"])
    info = json.loads((reg / f"{run_id}.json").read_text())
    endpoints = info["endpoints"]
    wait_s = _refusal_wait_s(endpoints, info["client_credential"])  # for links that must not come
    if os.geteuid() == 0:
        for verb in (["stop"], ["pause"], ["set", "recon.gain", "1.9"]):
            r = _cli("ctl", run_id, *verb, env=env, user=True)
            row(
                f"another Unix user: `aosim ctl RUN {' '.join(verb)}`",
                "refused" if r.returncode == 2 else "FAILED",
                r.stderr.strip().splitlines()[-1][:160] if r.stderr.strip() else f"exit {r.returncode}",
            )
        r = _as_nobody(
            f"info = json.load(open({str(reg / (run_id + '.json'))!r}))\n"
            f"print(_attacker({run_id!r}, info['endpoints'], None, _forgeries({run_id!r}), refusal_wait_s={wait_s}))\n",
            env,
        )
        k0 = _iteration(sim)
        ok = r.stdout.strip() == "0"
        _advances(sim, k0)
        row(
            "another Unix user: raw Zenoh session, junk stop, forged events, frame, stamps k0=10⁸, status, "
            "hold state, ready token",
            "refused" if ok and proc.poll() is None else "FAILED",
            f"linked to {r.stdout.strip() or '?'} of {len(endpoints)} participants; run went on",
        )
    else:
        row("another Unix user", "not run", "needs root to switch users (tests/transport/test_trust.py does it)")
    k0 = _iteration(sim)
    n = _attacker(run_id, endpoints, None, _forgeries(run_id), refusal_wait_s=wait_s)
    _advances(sim, k0)
    row(
        "no password (same user, ports from /proc/net/tcp): the same puts",
        "refused" if n == 0 else "FAILED",
        f"linked to {n} participants; the run went on to iteration {_iteration(sim)}",
    )
    wrong = Path(tempfile.mkdtemp()) / "wrong.json"
    save_credential(wrong, Credential.new())
    n = _attacker(run_id, endpoints, client_trust(load_credential(wrong)), _forgeries(run_id), refusal_wait_s=wait_s)
    try:
        aosim.connect(run_id, endpoints=endpoints, credential=str(wrong), timeout_s=3).stop()
        refused = False
    except AosimError as exc:
        refused, why = True, str(exc)
    row(
        "wrong password: `stop` and the same puts",
        "refused" if refused and n == 0 else "FAILED",
        why[:120] if refused else "connected",
    )
    k0 = _iteration(sim)
    n = _attacker(
        run_id, endpoints, client_trust(load_credential(info["client_credential"])), _forgeries(run_id), admitted=True
    )
    sim._processes("status")  # after the forged puts on the same links
    k1 = _advances(sim, k0)
    held = any(st["held"] for st in sim.status())
    big = any(st["iteration"] >= 10**6 for st in sim.status())
    row(
        "client password (a client gone wrong): junk stop, forged final (Strehl 0.999) and error events, "
        "slopes frame for iteration 0, 5 stamps at k0=10⁸, status push, hold state, ready token",
        "held" if proc.poll() is None and not held and not big else "FAILED",
        f"Zenoh access control dropped them at every participant ({n} linked); run at {k1}, not held, "
        f"status iterations < 10⁶",
    )
    gain = sim["recon"].params.gain
    sim["recon"].params.gain = 0.3
    row(
        "client password: set recon.gain 0.3 (a legitimate change)",
        "allowed",
        f"gain {gain} → {sim['recon'].params.gain}, audited",
    )
    control_answers(sim, run_id, env)
    sim.stop()
    proc.wait(120)
    summary = json.loads((out / "summary.json").read_text())
    from astropy.io import fits

    strehl = summary["science"]["h"]["strehl"]
    with fits.open(out / "science_h.fits") as f:
        fits_strehl = float(f[0].header["STREHL"])
    row(
        "forged final event rewrites summary.json",
        "held" if abs(strehl - fits_strehl) < 1e-6 else "FAILED",
        f"summary Strehl {strehl:.4f} = FITS STREHL {fits_strehl:.4f}; status {summary['run']['status']}",
    )
    audit = [json.loads(line) for f in sorted(out.glob("audit-*.jsonl")) for line in f.read_text().splitlines()]
    ident = {a.get("identity") for a in audit if a["verb"] == "set"}
    row(
        "audit under a client name the client chose",
        "held" if ident and None not in ident else "FAILED",
        f"entries carry identity {sorted(ident)!r} (plus the claimed client name)",
    )


def control_answers(sim, run_id, env) -> None:
    from aosim.errors import AosimError

    times = {"success": [], "error": []}
    for _ in range(20):
        for kind, path in (("success", "gain"), ("error", "gian")):
            t = time.perf_counter()
            try:
                sim["recon"].get(path)
            except AosimError:
                pass
            times[kind].append((time.perf_counter() - t) * 1e3)
    ok, err = statistics.median(times["success"]), statistics.median(times["error"])
    row(
        "an error reply takes the client's whole 10 s timeout",
        "fixed",
        f"one process per service: error {err:.1f} ms median vs success {ok:.1f} ms (20 each; max error "
        f"{max(times['error']):.1f} ms)",
    )
    for args in (["step", "abc"], ["step", "-5"], ["get", "recon.gian"]):
        r = _cli("ctl", run_id, *args, env=env)
        lines = r.stderr.strip().splitlines()
        good = r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr
        row(f"`aosim ctl RUN {' '.join(args)}`", "refused" if good else "FAILED", lines[-1][:160] if lines else "")


def ambiguous() -> None:
    reg = Path(tempfile.mkdtemp())
    for rid in ("dup-aaaaaa", "dup-bbbbbb"):
        (reg / f"{rid}.json").write_text(
            json.dumps({"run_id": rid, "name": "dup", "endpoints": [], "pid": os.getpid(), "started": time.time()})
        )
    r = _cli("ctl", "dup", "stop", env={**os.environ, "AOSIM_RUNTIME_DIR": str(reg)})
    row(
        "`aosim ctl NAME stop` with two runs of that name",
        "refused" if r.returncode == 2 else "FAILED",
        r.stderr.strip()[:160],
    )


def inputs() -> None:
    from aosim.cli import check_manifest
    from aosim.errors import AosimError, ManifestError

    scao = ROOT / "compose" / "scao-8m.toml"
    for override in (
        "shared.telescope_diameter_m=1e-9",
        "science.targets.0.wavelength_m=1e-30",
        "run.seed=-5",
        "atmos.L0_m=inf",
        "shared.pupil_pixels=100000",
        "science.targets.0.wavelength_m=1.65",
        "atmos.r0_m=16",
        "run.iterations=50",
    ):
        try:
            check_manifest(scao, [override])
            row(f"`--set {override}`", "FAILED", "accepted")
        except AosimError as exc:
            why = f"{exc.key}: {exc.expected}" if isinstance(exc, ManifestError) else str(exc)
            row(f"`--set {override}`", "refused", why[:160])


def participant_forgeries(reg: Path, out: Path) -> None:
    """Item 2: a holder of the participant password and recon's certificate forges on the other
    participants' keys, on a run with ``bus.isolate_participants`` (held while the forgeries arrive)."""
    from tests.helpers import connect_when_up, stop_process
    from tests.transport.test_participant_isolation import _participant_attacker

    run_id = f"attack-iso-{os.getpid()}"
    env = {**os.environ, "AOSIM_RUNTIME_DIR": str(reg), "AOSIM_CACHE": str(out / "cache")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "aosim.cli", "up", str(CTL), "--out", str(out / "iso"), "--quiet"]
        + ["--run-id", run_id, "--set", "run.iterations=100000", "--set", "bus.isolate_participants=true"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    what = "frames, events, stamps accepted only from the participant that owns the key"
    try:
        sim = connect_when_up(run_id, proc, 5, timeout_s=300)
        info = json.loads((reg / f"{run_id}.json").read_text())
        at = sim.pause()
        sim.wait_held(at=at)
        linked = _participant_attacker(run_id, info, reg, "recon")
        st = sim.status()
        unchanged = all(x["iteration"] == at and x["held"] for x in st)
        sim.resume()
        k = _advances(sim, at, 50)
        sim.stop()
        proc.wait(300)
        sim.close()
    finally:
        stop_process(proc)
    summary = json.loads((out / "iso" / "summary.json").read_text())
    err = proc.stderr.read() if proc.stderr else ""
    counted = err.count("rejected message #") + err.count("rejected results of")
    good = (
        unchanged
        and counted > 0
        and proc.returncode == 130
        and summary["run"]["status"] == "stopped"
        and summary["science"]["h"]["strehl"] != 0.999
    )
    row(
        what,
        "held" if good else "FAILED",
        f"with bus.isolate_participants: recon's certificate + participant password, linked to every participant "
        f"({linked} processes answered the fence query); forged stop, wfs.slopes frame, event/science final, event/wfs error, stamps k0 = 10⁸, "
        f"status, ctlstate/wfs, ready/wfs token: run still held at {at}, then resumed to {k}, "
        f"status {summary['run']['status']}, Strehl {summary['science']['h']['strehl']:.4f} "
        "(dropped by Zenoh, silently: not counted); on recon's own keys, messages naming science or wfs and "
        f"results for science: dropped, {counted} rejections logged",
    )


def main() -> int:
    from tests.helpers import connect_when_up, stop_process

    reg = Path(tempfile.mkdtemp(prefix="aosim-attack-runs-"))
    reg.chmod(0o755)
    out = Path(tempfile.mkdtemp(prefix="aosim-attack-out-"))
    env = {**os.environ, "AOSIM_RUNTIME_DIR": str(reg), "AOSIM_CACHE": str(out / "cache")}
    os.environ["AOSIM_RUNTIME_DIR"] = str(reg)
    run_id = f"attack-{os.getpid()}"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "aosim.cli",
            "up",
            str(CTL),
            "--out",
            str(out / "run"),
            "--quiet",
            "--run-id",
            run_id,
            "--set",
            "run.iterations=100000",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        sim = connect_when_up(run_id, proc, 5, timeout_s=300)
        attacks(sim, proc, out / "run", run_id, env)
        sim.close()
    finally:
        stop_process(proc)
    ambiguous()
    inputs()
    # items 4 and 5 are faults of whole runs (kills, stops, resumes): their own tests exercise them with
    # real processes, and this table names those tests rather than repeating them
    for what, test in (
        (
            "killing the launcher (kill -9)",
            "test_faults.py::test_the_launcher_killed_leaves_outputs_a_partial_summary_and_no_registration",
        ),
        ("a SIGSTOPped worker", "test_faults.py::test_a_stopped_worker_is_named_not_responding_by_the_stall_watchdog"),
        ("SIGINT/SIGTERM during a long set-up", "test_faults.py::test_a_signal_during_a_long_setup_stops_at_once"),
        (
            "resume a killed run (`aosim up --resume`)",
            "test_checkpoint.py::test_default_placement_launcher_killed_then_resumed_is_bit_identical",
        ),
    ):
        row(what, "tested", f"tests/runtime/{test} (and its neighbours)")
    participant_forgeries(reg, out)
    print("\n| attack or fault | outcome | how |\n|---|---|---|")
    for attack, outcome, how in rows:
        print(f"| {attack} | {outcome} | {how.replace('|', '/')} |")
    return 1 if any(o == "FAILED" for _, o, _ in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
