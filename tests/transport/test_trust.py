"""Only a run's own participants drive it (issue #17 item 1; docs/security.md), against real runs on
a real Zenoh bus: a stranger without the credential (another Unix user, a client with no or a wrong
password) cannot connect, stop, pause, set or forge; a client holding the credential may control the
run but Zenoh's access control drops anything it puts on the run's keys; the audit log records the
authenticated identity. Control errors come back as one line (item 6)."""

from __future__ import annotations

import json
import os
import secrets
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

import aosim
from aosim.errors import AosimError
from aosim.transport import frames
from tests.helpers import HANG_GUARD_S, MANIFESTS, ROOT, connected, run_cli, start_up

CTL = MANIFESTS / "ctl.toml"
NOBODY = 65534


@pytest.fixture
def shared_runtime_dir():
    """A run registry other users can list (as ~/.cache may be), so that only the credential files'
    own permissions keep a stranger out."""
    d = Path(tempfile.mkdtemp(prefix="aosim-trust-runs-"))
    d.chmod(0o755)
    yield d
    for f in d.iterdir():
        f.unlink()
    d.rmdir()


@pytest.fixture
def live_multi(tmp_path, shared_runtime_dir):
    run_id = f"trust-{os.getpid()}-{secrets.token_hex(2)}"
    env = {**os.environ, "AOSIM_CACHE": str(tmp_path / "cache"), "AOSIM_RUNTIME_DIR": str(shared_runtime_dir)}
    saved = os.environ.get("AOSIM_RUNTIME_DIR")
    os.environ["AOSIM_RUNTIME_DIR"] = str(shared_runtime_dir)
    try:
        proc = start_up(CTL, tmp_path / "out", "--quiet", "--run-id", run_id, env=env)
        with connected(proc, run_id, 5) as sim:
            yield sim, proc, tmp_path / "out", run_id, env
    finally:
        if saved is None:
            os.environ.pop("AOSIM_RUNTIME_DIR", None)
        else:
            os.environ["AOSIM_RUNTIME_DIR"] = saved


def _as_nobody(code: str, env: dict) -> subprocess.CompletedProcess:
    """Run ``code`` as uid/gid 65534: the interpreter starts as this user (Python itself may live
    where nobody can read), imports what it needs, then drops to the other user before it touches any
    of the run's files or the bus."""
    prelude = (
        "import json, os, sys\nimport zenoh, aosim.cli, aosim.control.client, aosim.control.registry\n"
        "import aosim.compose.manifest, aosim.transport.bus\nfrom tests.transport.test_trust import _attacker, _forgeries\n"
        f"os.setgroups([]); os.setgid({NOBODY}); os.setuid({NOBODY})\n"
        "assert os.getuid() != 0\n"
    )
    return subprocess.run(
        [sys.executable, "-c", prelude + code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )


def junk_peer_trust(info: dict, folder: Path):
    """Trust for a test peer that *listens* and sends junk to clients that connect to it: it holds
    the run's client password (a client gone wrong; nothing links without a credential) and accepts
    clients with its own user/password dictionary. Clients run no access control, so its junk reaches
    them, to be rejected and counted there."""
    from aosim.transport.trust import CLIENT_USER, Trust, load_credential, write_private

    cred = load_credential(info["client_credential"])
    users = folder / "junk-peer.users"
    write_private(users, f"{CLIENT_USER}:{cred.client_password}\n")
    return Trust(CLIENT_USER, cred.client_password, str(users))


def _iteration(sim) -> int:
    return min(st["iteration"] for st in sim.status())


def _advances(sim, beyond: int, n: int = 20) -> int:
    """Wait (on observed progress, no fixed time) until every process is ``n`` iterations past ``beyond``."""
    while (k := _iteration(sim)) < beyond + n:
        time.sleep(0.05)
    return k


def _refusal_wait_s(endpoints: list[str], client_credential: str) -> float:
    """How long a refused session waits for the links that must not come: 4 × what a session with the
    run's client credential took, just now, to link to every participant (at least 2 s). A refusal can
    only be seen as links that never come; a fixed wait would pass vacuously on a machine so loaded
    that even an admitted session had not linked yet. Both grow with the load."""
    import zenoh

    from aosim.transport.bus import zenoh_config
    from aosim.transport.trust import client_trust, load_credential

    trust = client_trust(load_credential(client_credential))
    t0 = time.monotonic()
    session = zenoh.open(zenoh_config([], endpoints, shm=False, trust=trust))
    try:
        while len(list(session.info.peers_zid())) < len(endpoints):
            time.sleep(0.02)
        return max(2.0, 4.0 * (time.monotonic() - t0))
    finally:
        session.close()


def _attacker(run_id, endpoints, trust, puts, admitted=False, refusal_wait_s: float | None = None) -> int:
    """Open a plain Zenoh session with ``trust`` (None: none), put each (key, payload) and declare a
    forged ready token; returns how many peers it reached. An ``admitted`` session waits until it has
    linked to every endpoint; any other waits ``refusal_wait_s`` (:func:`_refusal_wait_s`) for links
    that should not come, while the run goes on."""
    import zenoh

    from aosim.transport.bus import zenoh_config

    if not admitted and refusal_wait_s is None:
        raise TypeError("a session that should be refused needs refusal_wait_s (see _refusal_wait_s)")
    session = zenoh.open(zenoh_config([], endpoints, shm=False, trust=trust))
    try:
        deadline = time.monotonic() + (refusal_wait_s or 0.0)
        while len(list(session.info.peers_zid())) < len(endpoints) if admitted else time.monotonic() < deadline:
            time.sleep(0.05)
        peers = len(list(session.info.peers_zid()))
        tok = session.liveliness().declare_token(f"aosim/{run_id}/ready/intruder/0")
        for key, payload in puts:
            session.put(f"aosim/{run_id}/{key}", payload)
        tok.undeclare()
        return peers
    finally:
        session.close()


def _forgeries(run_id) -> list[tuple[str, bytes]]:
    slopes = np.zeros(2 * 52, np.float32)
    frame = frames.encode_frame(frames.make_header(run_id, "wfs", "slopes", 0, 0.0, slopes), slopes)
    final = {"type": "final", "process": "science", "results": {"science": {"status": "completed", "strehl": 0.999}}}
    return [
        ("stop", msgpack.packb({"reason": "intruder"})),
        ("event/science", msgpack.packb(final)),
        ("event/recon", msgpack.packb({"type": "error", "process": "recon", "message": "intruder text"})),
        ("data/wfs/slopes", frame),
        *[
            (f"stamps/{p}", msgpack.packb({"process": p, "k0": 10**8, "t": [1.0] * 4}))
            for p in ("atmos", "wfs", "dm", "recon", "science")
        ],
        ("status", msgpack.packb({"ok": True, "result": [{"process": "x", "iteration": 10**8}]})),
        ("ctlstate/recon", msgpack.packb({"process": "recon", "held": True, "hold_at": 0, "iteration": 0})),
    ]


def test_registry_credential_is_owner_only(live_multi):
    sim, proc, out, run_id, env = live_multi
    info = json.loads((Path(env["AOSIM_RUNTIME_DIR"]) / f"{run_id}.json").read_text())
    assert info["auth"] is True and "password" not in json.dumps(info)
    files = [f for f in Path(env["AOSIM_RUNTIME_DIR"]).iterdir() if f.name.startswith(f"{run_id}.local.")]
    assert len(files) == 3
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    client = json.loads(Path(info["client_credential"]).read_text())
    assert client["participant_password"] == "" and len(client["client_password"]) >= 16


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client as another Unix user")
def test_another_unix_user_cannot_drive_the_run(live_multi):
    """As uid 65534: `aosim ctl RUN stop|pause|set` cannot read the credential (exit 2, one line), and a
    raw Zenoh session without it reaches no participant; the run goes on."""
    sim, proc, out, run_id, env = live_multi
    k0 = _iteration(sim)
    info = json.loads((Path(env["AOSIM_RUNTIME_DIR"]) / f"{run_id}.json").read_text())
    wait_s = _refusal_wait_s(info["endpoints"], info["client_credential"])
    for verb in (["stop"], ["pause"], ["set", "recon.gain", "1.9"]):
        r = _as_nobody(f"sys.exit(aosim.cli.main(['ctl', {run_id!r}, *{verb!r}]))", env)
        assert r.returncode == 2, r.stderr
        assert "permission denied" in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    r = _as_nobody(
        f"info = json.load(open({str(Path(env['AOSIM_RUNTIME_DIR']) / (run_id + '.json'))!r}))\n"
        f"print(_attacker({run_id!r}, info['endpoints'], None, _forgeries({run_id!r}), refusal_wait_s={wait_s}))\n",
        env,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "0"  # no participant accepted the session
    _advances(sim, k0)
    assert proc.poll() is None
    assert not any(st["held"] for st in sim.status())
    assert sim["recon"].params.gain == 0.5


def test_wrong_or_missing_password_cannot_connect(live_multi, tmp_path):
    sim, proc, out, run_id, env = live_multi
    from aosim.transport.trust import Credential, save_credential

    wrong = tmp_path / "wrong.json"
    save_credential(wrong, Credential.new())
    info = json.loads((Path(env["AOSIM_RUNTIME_DIR"]) / f"{run_id}.json").read_text())
    endpoints = info["endpoints"]
    # as long as an admitted session takes to link, ×4: a fixed wait passes vacuously when even that is slower
    wait_s = _refusal_wait_s(endpoints, info["client_credential"])
    with pytest.raises(AosimError, match="credential is wrong"):
        aosim.connect(run_id, endpoints=endpoints, credential=str(wrong), timeout_s=wait_s)
    r = run_cli("ctl", run_id, "stop", "--credential", wrong, timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "could not open a session" in r.stderr and "Traceback" not in r.stderr
    from aosim.transport.trust import client_trust, load_credential

    k0 = _iteration(sim)
    assert _attacker(run_id, endpoints, None, _forgeries(run_id), refusal_wait_s=wait_s) == 0
    wrong_trust = client_trust(load_credential(wrong))
    assert _attacker(run_id, endpoints, wrong_trust, _forgeries(run_id), refusal_wait_s=wait_s) == 0
    _advances(sim, k0)
    assert proc.poll() is None


def test_a_client_with_the_credential_controls_but_cannot_forge(live_multi):
    """The client password lets a session query ctl/** (pause, set: audited with the authenticated
    identity) but Zenoh's access control drops whatever it puts on the run's keys: the forged stop,
    final, error, frame, stamps, status and hold state change nothing."""
    sim, proc, out, run_id, env = live_multi
    info = json.loads((Path(env["AOSIM_RUNTIME_DIR"]) / f"{run_id}.json").read_text())
    from aosim.transport.trust import client_trust, load_credential

    trust = client_trust(load_credential(info["client_credential"]))
    k0 = _iteration(sim)
    assert _attacker(run_id, info["endpoints"], trust, _forgeries(run_id), admitted=True) == len(info["endpoints"])
    # the forged puts travelled before this query on the same links: each process has handled them
    sim._processes("status")
    k1 = _advances(sim, k0)
    assert proc.poll() is None and all(st["iteration"] < 10**6 for st in sim.status())
    sim["recon"].params.gain = 0.3
    at = sim.pause()
    assert sim.wait_held() == at
    sim.stop()
    proc.wait(HANG_GUARD_S)
    assert proc.returncode == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["status"] == "stopped"
    assert summary["run"]["iterations_done"] >= k1 - 1
    assert summary["science"]["h"]["strehl"] != 0.999
    audit = [json.loads(line) for f in sorted(out.glob("audit-*.jsonl")) for line in f.read_text().splitlines()]
    gain = [a for a in audit if a["path"] == "gain"]
    assert gain and gain[0]["identity"].startswith("holder of the run's credential (Zenoh user/password")


def test_control_errors_are_one_line(live_multi):
    sim, proc, out, run_id, env = live_multi
    with pytest.raises(AosimError, match=r"recon\.gian: unknown parameter 'gian'; valid: .*gain"):
        sim["recon"].get("gian")
    with pytest.raises(AosimError, match=r"recon\.nosuch: unknown parameter 'nosuch'; valid: .*gain"):
        sim["recon"].set("nosuch", 1)
    for args, match in (
        (["step", "abc"], "a whole number of iterations >= 1, got 'abc'"),
        (["step", "-5"], "a whole number of iterations >= 1, got -5"),
        (["step", "0"], "got 0"),
        (["get", "recon.gian"], "unknown parameter 'gian'"),
    ):
        r = run_cli("ctl", run_id, *args, timeout=HANG_GUARD_S)
        assert r.returncode == 2 and match in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_an_ambiguous_run_name_is_refused(tmp_path):
    """Two live runs of one name: `aosim ctl NAME stop` lists their ids and picks neither."""
    reg = tmp_path / "runs"
    reg.mkdir()
    for rid in ("dup-aaaaaa", "dup-bbbbbb"):
        (reg / f"{rid}.json").write_text(
            json.dumps(
                {
                    "run_id": rid,
                    "name": "dup",
                    "endpoints": ["tcp/127.0.0.1:1"],
                    "pid": os.getpid(),
                    "started": time.time(),
                }
            )
        )
    r = run_cli("ctl", "dup", "stop", env={"AOSIM_RUNTIME_DIR": str(reg)}, timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "ambiguous" in r.stderr
    assert "dup-aaaaaa" in r.stderr and "dup-bbbbbb" in r.stderr and "Traceback" not in r.stderr


def test_credential_files_are_made_owner_only_and_loose_ones_refused(tmp_path):
    """`aosim credential FILE` makes a 0600 file (never overwriting one); a credential file others can
    read, or a malformed one, is refused in one line."""
    from aosim.transport.trust import load_credential

    path = tmp_path / "cred.json"
    old = os.umask(0o022)
    try:
        r = run_cli("credential", path, timeout=HANG_GUARD_S)
    finally:
        os.umask(old)
    assert r.returncode == 0 and stat.S_IMODE(path.stat().st_mode) == 0o600
    cred = load_credential(path)
    assert len(cred.participant_password) >= 16 and len(cred.client_password) >= 16
    r = run_cli("credential", path, timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "never overwritten" in r.stderr
    path.chmod(0o644)
    with pytest.raises(AosimError, match="readable by other users"):
        load_credential(path)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"client_password": "short"}))
    bad.chmod(0o600)
    with pytest.raises(AosimError, match="client_password: a string of >= 16 characters"):
        load_credential(bad)
