"""Each participant writes only its own keys (issue #17 item 2; docs/security.md): with
``bus.isolate_participants`` every link is mutual TLS with one certificate per participant, and Zenoh
access control by certificate name drops what a participant puts on another's keys. Against real runs
(one process per service) on a real Zenoh bus: a session holding the participant password and one
participant's certificate (recon's) forges a frame, events, stamps, a status and a hold state on the
other participants' keys (dropped by Zenoh), and puts messages on recon's own keys that name other
participants (dropped, logged and counted by aosim); the run goes on and ends with its own results. The same forgeries without
isolation break a run (the control: the forgeries are real)."""

from __future__ import annotations

import datetime
import json
import os
import secrets
import shutil
import stat
import subprocess
import sys
import time
import types
from pathlib import Path

import msgpack
import numpy as np
import pytest
from astropy.io import fits

from aosim.transport import frames
from tests.helpers import HANG_GUARD_S, MANIFESTS, ROOT, connect_when_up, run_cli, stop_process

CTL = MANIFESTS / "ctl.toml"
ISOLATE = "bus.isolate_participants=true"


def _start(tmp_path, registry: Path, *sets: str):
    run_id = f"iso-{os.getpid()}-{secrets.token_hex(2)}"
    env = {**os.environ, "AOSIM_CACHE": str(tmp_path / "cache"), "AOSIM_RUNTIME_DIR": str(registry)}
    args = ["up", str(CTL), "--out", str(tmp_path / "out"), "--quiet", "--run-id", run_id]
    for s in sets:
        args += ["--set", s]
    proc = subprocess.Popen(
        [sys.executable, "-m", "aosim.cli", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return run_id, proc


@pytest.fixture
def registry(tmp_path, monkeypatch):
    d = tmp_path / "runs"
    d.mkdir(mode=0o700)
    monkeypatch.setenv("AOSIM_RUNTIME_DIR", str(d))
    return d


def _forgeries(run_id: str) -> list[tuple[str, bytes]]:
    """What recon's certificate holder puts on other participants' keys: a stop (the launcher's key),
    a wfs.slopes frame for iteration 0 (kills an open run: "a frame was lost"), a forged final of science (rewrote
    summary.json), an error event of wfs (failed the run with the attacker's text), stamps at
    k0 = 10**8 (froze the launcher), a status push and a hold state of wfs."""
    slopes = np.zeros(2 * 52, np.float32)
    frame = frames.encode_frame(frames.make_header(run_id, "wfs", "slopes", 0, 0.0, slopes), slopes)
    final = {"type": "final", "process": "science", "results": {"science": {"status": "completed", "strehl": 0.999}}}
    return [
        ("stop", msgpack.packb({"reason": "intruder", "by": "recon"})),
        ("data/wfs/slopes", frame),
        ("event/science", msgpack.packb(final)),
        ("event/wfs", msgpack.packb({"type": "error", "process": "wfs", "message": "intruder text"})),
        *[
            (f"stamps/{p}", msgpack.packb({"process": p, "k0": 10**8, "t": [1.0] * 4}))
            for p in ("atmos", "wfs", "dm", "science")
        ],
        ("status", msgpack.packb({"ok": True, "result": [{"process": "x", "iteration": 10**8}]})),
        ("ctlstate/wfs", msgpack.packb({"process": "wfs", "held": True, "hold_at": 0, "iteration": 0})),
    ]


def _claims() -> list[tuple[str, bytes]]:
    """What recon's certificate holder puts on recon's own keys (Zenoh lets these through) while naming
    another participant, or results of another's service: aosim drops, logs and counts each."""
    final = {"type": "final", "process": "science", "results": {"science": {"status": "completed", "strehl": 0.999}}}
    own_final = {"type": "final", "process": "recon", "results": {"science": {"status": "completed", "strehl": 0.999}}}
    return [
        ("event/recon", msgpack.packb(final)),
        ("event/recon", msgpack.packb(own_final)),
        ("event/recon", msgpack.packb({"type": "error", "process": "wfs", "message": "intruder text"})),
        ("stamps/recon", msgpack.packb({"process": "wfs", "k0": 10**8, "t": [1.0] * 4})),
        ("ctlstate/recon", msgpack.packb({"process": "wfs", "held": True, "hold_at": 0, "iteration": 0})),
        ("setup/recon", msgpack.packb({"process": "wfs", "seq": 0, "phase": "intruder", "period_s": 0.5})),
    ]


def _participant_attacker(run_id: str, info: dict, registry: Path, as_process: str | None) -> int:
    """A Zenoh session with the run's participant password (and ``as_process``'s certificate when the
    run isolates participants) that links to every participant, declares a forged ``ready`` token of
    wfs, puts the forgeries, then queries every process's ``ctl/_run`` over the same links: each reply
    comes after that process has handled (or Zenoh has dropped) what came before it on the link.
    Returns how many processes replied."""
    from aosim.transport.trust import Tls, load_credential

    cred = load_credential(registry / f"{run_id}.local.participant.json")
    tls = None
    if as_process is not None:
        d = Path(info["isolation"]["dir"])
        tls = Tls(str(d / "ca.pem"), str(d / f"{as_process}.pem"), str(d / f"{as_process}.key"))
    return forge_as_participant(run_id, info["endpoints"], cred.participant_password, tls, as_process == "recon")


def forge_as_participant(run_id: str, endpoints: list[str], password: str, tls, claims: bool) -> int:
    """The attack of :func:`_participant_attacker` from its parts (also run in a network namespace by
    the two-host test): the participant ``password``, ``tls`` (a Tls of one participant's certificate,
    or None), and with ``claims`` recon's claims on its own keys as well. Returns how many processes
    replied to the fence."""
    import zenoh

    from aosim.transport.bus import zenoh_config
    from aosim.transport.trust import PARTICIPANT_USER, Trust

    trust = Trust(PARTICIPANT_USER, password, tls=tls)
    session = zenoh.open(zenoh_config([], endpoints, shm=False, trust=trust))
    try:
        deadline = time.monotonic() + HANG_GUARD_S  # a hang guard: the links normally come in well under a second
        while len(list(session.info.peers_zid())) < len(endpoints):
            assert time.monotonic() < deadline, "the participant credential holder never linked"
            time.sleep(0.05)
        tok = session.liveliness().declare_token(f"aosim/{run_id}/ready/wfs/0123456789abcdef")
        for key, payload in _forgeries(run_id) + (_claims() if claims else []):
            session.put(f"aosim/{run_id}/{key}", payload)
        replies = list(
            session.get(
                f"aosim/{run_id}/ctl/_run/*",
                payload=msgpack.packb({"verb": "status", "client": "fence"}),
                timeout=HANG_GUARD_S,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
        )
        tok.undeclare()
        return sum(r.ok is not None for r in replies)
    finally:
        session.close()


def _info(registry: Path, run_id: str) -> dict:
    return json.loads((registry / f"{run_id}.json").read_text())


def _iteration(sim) -> int:
    return min(st["iteration"] for st in sim.status())


def test_forgeries_by_a_participant_are_dropped(tmp_path, registry):
    """With isolation, recon's certificate holder forges on wfs's, science's and the launcher's keys
    while the run is held: nothing it sent takes effect (the forged hold state, frame, stamps, error
    and final are dropped), the run resumes, is stopped by its client and writes its own results."""
    run_id, proc = _start(tmp_path, registry, ISOLATE)
    sim = None
    try:
        sim = connect_when_up(run_id, proc, 5)
        info = _info(registry, run_id)
        assert all(e.startswith("tls/") for e in info["endpoints"])
        at = sim.pause()
        assert sim.wait_held(at=at) == at
        assert _participant_attacker(run_id, info, registry, "recon") == 5  # linked, fenced
        assert proc.poll() is None
        st = sim.status()
        assert all(s["iteration"] == at for s in st) and all(s["held"] for s in st)
        sim.resume()
        deadline = time.monotonic() + 300  # hang guard; the wait follows observed progress
        while (k := _iteration(sim)) < at + 50:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, f"the run made no progress past {k}"
            time.sleep(0.05)
        assert all(s["iteration"] < 10**6 and not s["held"] for s in sim.status())
        sim.stop()
        proc.wait(HANG_GUARD_S)
    finally:
        if sim is not None:
            sim.close()
        stop_process(proc)
    err = proc.stderr.read() if proc.stderr else ""
    assert proc.returncode == 130, err
    assert "intruder" not in err and "lost" not in err
    # what Zenoh let through (recon's own keys, naming others) was dropped by aosim, logged and counted
    assert "rejected message #" in err and "on event/recon: it names 'science', not 'recon'" in err
    assert "on stamps/recon: it names 'wfs'" in err and "on ctlstate/recon: it names 'wfs'" in err
    assert "rejected results of ['science'] sent by 'recon'" in err
    out = tmp_path / "out"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["status"] == "stopped"
    assert summary["run"]["iterations_done"] >= at + 50
    with fits.open(out / summary["science"]["h"]["fits"]) as hdus:
        assert hdus[0].header["STREHL"] == summary["science"]["h"]["strehl"] != 0.999
    # the run's certificates went with it
    assert not list(registry.glob(f"{run_id}.*"))


def test_without_isolation_the_same_forgeries_break_the_run(tmp_path, registry):
    """The control: a participant password holder on an open (tcp, user/password only) run sends the
    same forgeries, and the run ends on them."""
    run_id, proc = _start(tmp_path, registry)
    sim = None
    try:
        sim = connect_when_up(run_id, proc, 5)
        _participant_attacker(run_id, _info(registry, run_id), registry, None)
        proc.wait(HANG_GUARD_S)
    finally:
        if sim is not None:
            sim.close()
        stop_process(proc)
    # the run (100000 iterations) ended by itself, within proc.wait: failed by the forged frame or
    # error event, or stopped by the forged stop, whichever its processes handled first
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["run"]["status"] in ("failed", "stopped")
    assert summary["run"]["iterations_done"] < 100000


def test_certificates_are_owner_only_and_workers_get_paths(tmp_path, registry):
    """The run's certificates: a folder 0700 in the registry, every file 0600, the CA's private key
    nowhere; the registry entry and the workers' command lines hold paths, never key material."""
    run_id, proc = _start(tmp_path, registry, ISOLATE)
    sim = None
    try:
        sim = connect_when_up(run_id, proc, 5)
        info = _info(registry, run_id)
        d = Path(info["isolation"]["dir"])
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        names = sorted(f.name for f in d.iterdir())
        assert "ca.key" not in names and "ca.pem" in names and "acl.json" in names
        for p in ("launcher-local", "atmos", "wfs", "recon", "dm", "science", "aosim.client"):
            assert f"{p}.pem" in names and f"{p}.key" in names
        for f in d.iterdir():
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
        assert "PRIVATE KEY" not in json.dumps(info)
        cred = json.loads((registry / f"{run_id}.local.participant.json").read_text())
        acl = json.loads((d / "acl.json").read_text())
        assert acl["default_permission"] == "deny"
        wfs = next(r for r in acl["rules"] if r["id"] == "wfs:put")
        assert f"aosim/{run_id}/data/wfs/*" in wfs["key_exprs"]
        assert not any("recon" in k for k in wfs["key_exprs"])
        workers = 0
        for pid in os.listdir("/proc"):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if run_id in cmd and "aosim.runtime.worker" in cmd:
                workers += 1
                assert "PRIVATE KEY" not in cmd and str(d) in cmd
                assert cred["participant_password"] not in cmd
        assert workers >= 5  # every process of the run was looked at
        # clients come in over mutual TLS with the run's client certificate and its access control
        assert sim.status()
        r = run_cli("ctl", run_id, "set", "recon.gain", "0.3", timeout=HANG_GUARD_S)
        assert r.returncode == 0, r.stderr
        assert sim["recon"].params.gain == 0.3
        r = run_cli("ps", timeout=HANG_GUARD_S)
        assert r.returncode == 0 and run_id in r.stdout, r.stdout + r.stderr
    finally:
        if sim is not None:
            sim.close()
        stop_process(proc)


# a run of ctl.toml across two hosts: the sensing half on a, the rest on b
TWO_HOSTS = {"atmos": "a", "wfs": "a", "recon": "b", "dm": "b", "science": "b"}
HOST_PARTICIPANTS = {"a": ["launcher-a", "atmos", "wfs"], "b": ["launcher-b", "recon", "dm", "science"]}


def _two_host_sets(addr_a: str, addr_b: str, port_base: int = 7641) -> list[str]:
    sets = [f"hosts.a.address={addr_a}", f"hosts.b.address={addr_b}", ISOLATE, "bus.shm=false"]
    sets += [f"bus.port_base={port_base}"]
    return sets + [f"{svc}.host={host}" for svc, host in TWO_HOSTS.items()]


def _as_args(sets: list[str]) -> list[str]:
    return [word for s in sets for word in ("--set", s)]


def _copy_for_host(tmp_path: Path, host: str) -> Path:
    """What one host is given: a copy of the credential and, of its .pki folder, the CA's certificate,
    the client's and this host's participants' certificates and keys (not the other host's)."""
    d = tmp_path / host
    (d / "cred.pki").mkdir(parents=True, mode=0o700)
    shutil.copy(tmp_path / "cred.json", d / "cred.json")  # keeps its 0600
    names = ["ca.pem", "aosim.client.pem", "aosim.client.key"]
    names += [f"{n}.{ext}" for n in HOST_PARTICIPANTS[host] for ext in ("pem", "key")]
    for name in names:
        shutil.copy(tmp_path / "cred.pki" / name, d / "cred.pki" / name)
    return d / "cred.json"


# run in network namespace b (a client and an attacker there, with host b's copy of the credential):
# pause the run, forge with recon's certificate on the keys of wfs (host a), science and the
# launchers, fence, check the run is still held, resume, wait for 50 more iterations, stop
_DRIVER = """
import json, sys, time
from pathlib import Path
import aosim
from aosim.errors import AosimError
from aosim.transport.trust import Tls, load_credential
from tests.helpers import HANG_GUARD_S, REPLY_GUARD_S
from tests.transport.test_participant_isolation import forge_as_participant

run_id, cred, endpoints = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
deadline = time.monotonic() + HANG_GUARD_S  # a hang guard: every wait below follows observed progress
while True:
    try:
        sim = aosim.connect(run_id, endpoints=endpoints, credential=cred)
        if len(sim.services) == 5:
            sim.timeout_s = REPLY_GUARD_S  # once up, each request may wait as long as a loaded machine needs
            break
        sim.close()
    except AosimError:
        pass
    assert time.monotonic() < deadline, "the run never came up"
    time.sleep(0.3)
at = sim.pause()
held = sim.wait_held(at=at)
d = Path(cred).with_name("cred.pki")
recon = Tls(str(d / "ca.pem"), str(d / "recon.pem"), str(d / "recon.key"))
fenced = forge_as_participant(run_id, endpoints, load_credential(cred).participant_password, recon, True)
st = sim.status()
still_held = all(s["iteration"] == at and s["held"] for s in st)
sim.resume()
while min(s["iteration"] for s in sim.status()) < at + 50:
    assert time.monotonic() < deadline, "no progress after resume"
    time.sleep(0.05)
top = max(s["iteration"] for s in sim.status())
sim.stop()
sim.close()
print(json.dumps({"at": at, "held": held, "fenced": fenced, "still_held": still_held, "top": top}))
"""


@pytest.mark.netns
def test_across_hosts_a_participant_cannot_forge_on_another_participants_keys(tmp_path):
    """``bus.isolate_participants`` across two hosts (network namespaces): the run's certificates are
    made ahead of it beside the credential (``aosim credential FILE --isolation MANIFEST``), each host
    is given its own; a client on host b drives the run with its copy; recon's certificate holder on
    host b forges on wfs's keys (host a), science's and the launchers': Zenoh drops it all at every
    participant, the run resumes, is stopped by its client, and writes its own results."""
    from tests import netns
    from tests.helpers import start_up

    why = netns.available()
    if why:
        pytest.skip(f"two-host isolation test skipped: {why}")
    from aosim.compose.manifest import load_manifest
    from aosim.transport.session_plan import plan

    run_id = f"iso-2h-{os.getpid()}"
    with netns.two_hosts("10.213.81") as ((ns_a, addr_a), (ns_b, addr_b)):
        sets = _two_host_sets(addr_a, addr_b, 7641)
        r = run_cli("credential", tmp_path / "cred.json", "--isolation", CTL, *_as_args(sets), timeout=HANG_GUARD_S)
        assert r.returncode == 0 and "cred.pki" in r.stdout, r.stdout + r.stderr
        creds = {h: _copy_for_host(tmp_path, h) for h in ("a", "b")}
        endpoints = [p.endpoint for p in plan(load_manifest(CTL, sets))]
        assert all(e.startswith("tls/") for e in endpoints)
        procs = {
            h: start_up(
                CTL,
                tmp_path / h / "out",
                "--host",
                h,
                "--quiet",
                "--run-id",
                run_id,
                "--credential",
                creds[h],
                *_as_args(sets),
                env={"AOSIM_RUNTIME_DIR": str(tmp_path / h / "runs"), "AOSIM_CACHE": str(tmp_path / "cache")},
                prefix=["ip", "netns", "exec", ns],
            )
            for h, ns in (("a", ns_a), ("b", ns_b))
        }
        try:
            driver = subprocess.run(
                [
                    "ip",
                    "netns",
                    "exec",
                    ns_b,
                    sys.executable,
                    "-c",
                    _DRIVER,
                    run_id,
                    str(creds["b"]),
                    json.dumps(endpoints),
                ],
                cwd=ROOT,
                env={**os.environ, "AOSIM_RUNTIME_DIR": str(tmp_path / "client-runs")},
                capture_output=True,
                text=True,
                timeout=HANG_GUARD_S,
            )
            if driver.returncode != 0:  # the driver never stopped the run: stop it, and say what the driver saw
                for p in procs.values():
                    stop_process(p)
            errs = {}
            for h, p in procs.items():
                errs[h] = p.communicate(timeout=HANG_GUARD_S)[1]
        finally:
            for p in procs.values():
                stop_process(p)
    assert driver.returncode == 0, driver.stdout + driver.stderr + "".join(errs.values())
    seen = json.loads(driver.stdout.strip().splitlines()[-1])
    assert seen["held"] == seen["at"] and seen["still_held"], seen
    assert seen["fenced"] == 5 and seen["top"] >= seen["at"] + 50, seen
    for h, p in procs.items():
        assert p.returncode == 130, f"host {h}: {errs[h]}"
        assert "intruder" not in errs[h] and "lost" not in errs[h], errs[h]
    # what Zenoh let through (recon's own keys, naming others) was dropped by aosim, logged and counted
    assert "on event/recon: it names 'science', not 'recon'" in errs["a"] + errs["b"]
    summary = json.loads((tmp_path / "a" / "out" / "summary.json").read_text())
    assert summary["run"]["status"] == "stopped" and summary["run"]["iterations_done"] >= seen["at"] + 50
    with fits.open(tmp_path / "b" / "out" / summary["science"]["h"]["fits"]) as hdus:
        assert hdus[0].header["STREHL"] == summary["science"]["h"]["strehl"] != 0.999
    for h in ("a", "b"):  # each launcher's copies of the certificates went with the run
        assert not list((tmp_path / h / "runs").glob(f"{run_id}.*"))


def test_across_hosts_isolation_needs_the_certificates_made_ahead(tmp_path):
    """Without ``<credential>.pki`` beside the credential, a launcher of a run across hosts with
    isolation refuses before it starts anything: exit 2, one line naming the folder and the command."""
    r = run_cli("credential", tmp_path / "cred.json", timeout=HANG_GUARD_S)
    assert r.returncode == 0, r.stderr
    sets = _two_host_sets("127.0.0.1", "127.0.0.2")
    args = ["up", CTL, "--host", "a", "--credential", tmp_path / "cred.json", "--out", tmp_path / "out"]
    r = run_cli(*args, *_as_args(sets), timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"{tmp_path / 'cred.pki'} is missing" in r.stderr and "aosim credential FILE --isolation" in r.stderr
    # the command refuses a manifest that does not isolate, and never overwrites certificates
    r = run_cli("credential", tmp_path / "c2.json", "--isolation", CTL, timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "bus.isolate_participants is false" in r.stderr, r.stderr
    assert not (tmp_path / "c2.json").exists()
    (tmp_path / "c3.pki").mkdir()
    r = run_cli("credential", tmp_path / "c3.json", "--isolation", CTL, *_as_args(sets), timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "never overwritten" in r.stderr, r.stderr
    r = run_cli("credential", tmp_path / "c4.pki", "--isolation", CTL, *_as_args(sets), timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "does not end in .pki" in r.stderr, r.stderr
    r = run_cli("credential", tmp_path / "c5.json", *_as_args(sets), timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "go with --isolation" in r.stderr and not (tmp_path / "c5.json").exists()
    assert "Traceback" not in r.stderr


def test_given_certificates_are_checked_before_use(tmp_path):
    """A launcher checks the certificates it is given for its own participants: each must be there
    with its key, be signed by the folder's CA, carry the participant's name and name the address it
    listens on; each refusal names the file. Every host's certificate names that host's address."""
    from cryptography import x509

    from aosim.errors import AosimError
    from aosim.transport.pki import check_certificates

    sets = _two_host_sets("10.0.0.1", "10.0.0.2")
    for name in ("cred", "other"):
        r = run_cli("credential", tmp_path / f"{name}.json", "--isolation", CTL, *_as_args(sets), timeout=HANG_GUARD_S)
        assert r.returncode == 0, r.stderr
    d, other = tmp_path / "cred.pki", tmp_path / "other.pki"
    for host, names in HOST_PARTICIPANTS.items():
        address = {"a": "10.0.0.1", "b": "10.0.0.2"}[host]
        check_certificates(d, {n: address for n in names})  # as made: accepted
        cert = x509.load_pem_x509_certificate((d / f"{names[0]}.pem").read_bytes())
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert address in [str(a) for a in san.get_values_for_type(x509.IPAddress)]
    with pytest.raises(AosimError, match=r"wfs\.pem: a certificate naming 10\.0\.0\.2"):
        check_certificates(d, {"wfs": "10.0.0.2"})  # wfs runs on a
    with pytest.raises(AosimError, match=r"wfs\.pem: a certificate for 'wfs', got one for \['atmos'\]"):
        shutil.copy(d / "atmos.pem", d / "wfs.pem")  # atmos's certificate and key in wfs's place
        shutil.copy(d / "atmos.key", d / "wfs.key")
        check_certificates(d, {"wfs": "10.0.0.1"})
    shutil.copy(other / "wfs.pem", d / "wfs.pem")  # another run's CA signed it
    with pytest.raises(AosimError, match=r"wfs\.pem: not signed by the CA in ca\.pem"):
        check_certificates(d, {"wfs": "10.0.0.1"})
    (d / "dm.key").unlink()
    with pytest.raises(AosimError, match=r"dm\.key: No such file"):
        check_certificates(d, {"dm": "10.0.0.2"})
    os.chmod(d / "science.key", 0o644)  # a key copied without its mode
    with pytest.raises(AosimError, match=r"science\.key: readable by other users \(mode 644\); chmod 600 it"):
        check_certificates(d, {"science": "10.0.0.2"})
    shutil.copy(d / "recon.key", d / "launcher-b.key")  # another participant's key
    with pytest.raises(AosimError, match=r"launcher-b\.key: not the private key of launcher-b\.pem"):
        check_certificates(d, {"launcher-b": "10.0.0.2"})
    (d / "recon.key").write_bytes(b"\xff\xfe not a key")
    os.chmod(d / "recon.key", 0o600)
    with pytest.raises(AosimError, match=r"recon\.key: not an unencrypted PEM private key"):
        check_certificates(d, {"recon": "10.0.0.2"})


def test_expired_certificates_are_refused(tmp_path, monkeypatch):
    """A run's certificates outlive no more than their validity dates: a launcher (or client) given
    ones out of date refuses them, naming the file and the dates, rather than failing its handshakes."""
    from aosim.errors import AosimError
    from aosim.transport import pki

    pki.make_run_pki(tmp_path / "old.pki", ["wfs"], "10.0.0.1")
    pki.check_certificates(tmp_path / "old.pki", {"wfs": "10.0.0.1"})  # valid today

    class Later(datetime.datetime):  # the clock as it reads a day after the certificates ran out
        @classmethod
        def now(cls, tz=None):
            return datetime.datetime.now(tz) + datetime.timedelta(days=pki.VALID_DAYS + 1)

    monkeypatch.setattr(pki, "datetime", types.SimpleNamespace(datetime=Later, timezone=datetime.timezone))
    with pytest.raises(AosimError, match=r"wfs\.pem: valid from .* UTC, not now"):
        pki.check_certificates(tmp_path / "old.pki", {"wfs": "10.0.0.1"})


@pytest.mark.parametrize(
    "sets, expected",
    [
        (["bus.auth=false"], "bus.auth = true"),
        (["bus.tls=true"], "bus.tls = false"),
    ],
)
def test_isolation_refuses_what_it_cannot_do(sets, expected):
    args = ["check", CTL, "--set", ISOLATE]
    for s in sets:
        args += ["--set", s]
    r = run_cli(*args, timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "bus.isolate_participants" in r.stderr and expected in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_run_pki_names_each_participant_and_keeps_no_ca_key(tmp_path):
    """The run's certificates (no run, no bus): CN = the participant's name, the listen address in
    subjectAltName, signed by the run's CA, keys 0600 in a 0700 folder, the CA's key written nowhere."""
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    from aosim.transport.pki import make_run_pki

    folder = tmp_path / "pki"
    made = make_run_pki(folder, ["launcher-local", "wfs"], "127.0.0.1")
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert sorted(f.name for f in folder.iterdir()) == sorted(
        ["ca.pem", "launcher-local.pem", "launcher-local.key", "wfs.pem", "wfs.key"]
    )
    ca = x509.load_pem_x509_certificate(Path(made["ca"][0]).read_bytes())
    for name in ("launcher-local", "wfs"):
        cert = x509.load_pem_x509_certificate(Path(made[name][0]).read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "127.0.0.1" in [str(a) for a in san.get_values_for_type(x509.IPAddress)]
        assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)
        cert.verify_directly_issued_by(ca)  # raises if the run's CA did not sign it
        assert stat.S_IMODE(Path(made[name][1]).stat().st_mode) == 0o600


def test_a_process_reports_results_for_its_own_services_only():
    """The launcher takes a final's results only for the services of the process that sent it (the
    event's key names that process); the rest is dropped and counted."""
    from aosim.runtime.launcher import RunWatcher

    w = RunWatcher({"recon": ["wfs1", "recon"], "science": ["science"]})
    w.on_event({"type": "final", "process": "recon", "results": {"recon": {"ok": 1}, "science": {"strehl": 0.999}}})
    assert w.results == {"recon": {"ok": 1}} and w.rejected == 1
    w.on_event({"type": "final", "process": "science", "results": {"science": {"strehl": 0.5}}})
    assert w.results == {"recon": {"ok": 1}, "science": {"strehl": 0.5}} and w.rejected == 1
    w.on_event({"type": "final", "process": "nobody", "results": "junk"})
    assert w.rejected == 1 and len(w.results) == 2


def test_an_isolated_run_gives_the_same_bits(tmp_path, registry):
    """Mutual TLS, per-participant certificates and the access control change nothing in the
    results: the same run (one process per service, fixed seed) with and without isolation writes
    bit-identical FITS."""
    out = {}
    for iso in (False, True):
        d = tmp_path / f"iso-{iso}"
        args = ["up", CTL, "--out", d, "--quiet", "--iterations", "150", "--run-id", f"bits-{iso}-{os.getpid()}"]
        r = run_cli(*args, "--set", f"bus.isolate_participants={str(iso).lower()}", timeout=HANG_GUARD_S)
        assert r.returncode == 0, r.stderr
        summary = json.loads((d / "summary.json").read_text())
        assert summary["run"]["status"] == "completed" and summary["run"]["iterations_done"] == 150
        with fits.open(d / summary["science"]["h"]["fits"]) as hdus:
            out[iso] = [h.data.copy() for h in hdus if h.data is not None]
    assert len(out[True]) == len(out[False]) > 0
    for a, b in zip(out[False], out[True]):
        assert np.array_equal(a, b)
