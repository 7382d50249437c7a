"""Live control on the bus: status, pause/step/resume, validated sets with an audit log, snapshots,
several clients, authenticated exec — against real runs (one process, and one process per service)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import aosim
from aosim.errors import AosimError
from aosim.control.queryables import exec_fields, mac
from tests.helpers import (
    HANG_GUARD_S,
    MANIFESTS,
    REPLY_GUARD_S,
    ROOT,
    connected,
    run_cli,
    start_up,
    stop_process,
    wait_registered,
)

CTL = MANIFESTS / "ctl.toml"
SECRET = "correct horse battery staple 42"


@pytest.fixture(params=["single", "multi"])
def live_run(request, tmp_path):
    run_id = f"ctl-{request.param}-{os.getpid()}"
    proc = start_up(
        CTL,
        tmp_path / "out",
        "--quiet",
        "--run-id",
        run_id,
        "--enable-exec",
        *(["--single-process"] if request.param == "single" else []),
        env={"AOSIM_EXEC_SECRET": SECRET, "AOSIM_CACHE": str(tmp_path / "cache")},
    )
    with connected(proc, run_id, 5) as sim:
        yield sim, proc, tmp_path / "out", run_id


def test_pause_step_set_snapshot_resume_stop(live_run):
    sim, proc, out, run_id = live_run
    assert sorted(sim.services) == ["atmos", "dm", "recon", "science", "wfs"]
    # the run's status is one reply (the launcher's, or the only process's), however many processes
    assert list(sim._replies("_status", {"verb": "status"})) == ["_status"]
    assert sorted(st["process"] for st in sim._processes("status")) == sorted(st["process"] for st in sim.status())
    at = sim.pause()
    held = sim.wait_held()
    assert held == at and all(s["iteration"] == at for s in sim.status())  # every process at one boundary
    assert all(s["held"] and s["hold_at"] == at for s in sim.status())
    time.sleep(0.3)
    assert all(s["iteration"] == at for s in sim.status())  # and it stays there
    assert sim.step(5) == at + 5
    assert sim.wait_held() == at + 5
    # a validated change, applied between iterations, recorded with its iteration
    sim["recon"].params.gain = 0.3
    assert sim["recon"].params.gain == 0.3
    for bad, match in (
        (lambda: sim["recon"].set("gain", 5.0), "< 2.0"),
        (lambda: sim["recon"].set("gain", "x"), "number"),
        (lambda: sim["recon"].set("nosuch", 1), "unknown parameter .nosuch.; valid: "),
        (lambda: sim["wfs"].set("n_subaps", 4), "not settable"),
        (lambda: sim["recon"].set("gain", 0.2, units="m"), "units"),
    ):
        with pytest.raises(AosimError, match=match):
            bad()
    offset = np.zeros_like(sim["dm"].get("offset"))
    offset[0] = 1e-8
    sim["dm"].set("offset", offset)
    with pytest.raises(AosimError, match="shape"):
        sim["dm"].set("offset", np.zeros(3))
    psf = sim["science.h"].psf
    assert psf.ndim == 2 and abs(float(psf.sum()) - 1) < 1e-3
    assert sim["science"].psf.shape == (1,) + psf.shape
    # a second client sees the same thing; closing it does not disturb the first
    with aosim.connect(run_id, timeout_s=REPLY_GUARD_S) as other:
        assert other["recon"].params.gain == 0.3
    sim.resume()

    # on observed progress: the run moves on past the hold (a guard, not an expected time). With
    # several processes the launcher's status joins two streams, the iterations and each process's
    # hold state, which arrive separately: the iterations may pass the hold before the state saying
    # "released" arrives, so the wait is for all of it
    def released(states):
        return all(s["iteration"] > at + 5 and not s["held"] and s["hold_at"] is None for s in states)

    deadline = time.monotonic() + HANG_GUARD_S
    while not released(sim.status()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert released(sim.status())
    sim.stop()
    proc.wait(HANG_GUARD_S)
    assert proc.returncode == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["status"] == "stopped"
    audit = [json.loads(line) for f in sorted(out.glob("audit-*.jsonl")) for line in f.read_text().splitlines()]
    gain = [a for a in audit if a["path"] == "gain" and a["verb"] == "set"]
    assert gain and gain[0]["iteration"] == at + 5 and gain[0]["value"] == 0.3
    assert any(a["path"] == "offset" for a in audit)


def test_polled_status_comes_from_the_launchers_push(live_run, request):
    """A client polling status() at 10 Hz is answered from the status the launcher pushes every 0.1 s
    (one process per service), not by a query a poll; never by a push from before its own last request
    or one it cannot be sure is fresh; and a malformed push is rejected, counted, and answered by a
    query. With one process there is no launcher: every poll is a query."""
    import zenoh

    from aosim.control.client import STATUS_FRESH_S
    from aosim.transport.bus import free_ports, zenoh_config
    from aosim.control.registry import find

    sim, proc, out, run_id = live_run
    multi = "multi" in request.node.callspec.id
    expected = sorted(st["process"] for st in sim._processes("status"))

    def poll(n: int) -> tuple[int, list[list[dict]]]:
        q0, got = sim.status_queries, []
        for _ in range(n):
            got.append(sim.status())
            time.sleep(0.1)
        return sim.status_queries - q0, got

    # poll until what the statuses say has moved on through more than 10 iterations: on observed
    # progress (a loaded machine may run the loop slower than any fixed number of polls shows)
    queries, got = poll(30)
    deadline = time.monotonic() + HANG_GUARD_S
    while len({max(st["iteration"] for st in st_list) for st_list in got}) <= 10:
        assert time.monotonic() < deadline and proc.poll() is None, got[-1]
        more_queries, more = poll(10)
        queries, got = queries + more_queries, got + more
    assert all(sorted(st["process"] for st in st_list) == expected for st_list in got)
    its = [max(st["iteration"] for st in st_list) for st_list in got]
    assert its[-1] > its[0], its  # the run moves on in what the pushes say
    if not multi:
        assert queries == len(got)
        return
    # the subscription starts with the first call; pushes follow within ~0.1 s plus Zenoh's discovery.
    # A push that a loaded machine delays past STATUS_FRESH_S makes that poll a query (by design), so
    # poll on until 20 polls were answered by pushes, and ask that pushes answered most polls: a client
    # that ignored the pushes would query every time and fail both
    deadline = time.monotonic() + HANG_GUARD_S
    while len(got) - queries < 20 and len(got) < 300:  # 300 polls: the ratio below says if pushes never came
        assert time.monotonic() < deadline and proc.poll() is None, f"{queries} of {len(got)} polls were queries"
        more_queries, more = poll(10)
        queries, got = queries + more_queries, got + more
    assert queries <= len(got) // 2, f"{queries} of {len(got)} polls were queries"
    # a pause is never answered by a status from before it: the first call after it asks the run
    at = sim.pause()
    q0 = sim.status_queries
    sim.status()
    assert sim.status_queries == q0 + 1
    assert sim.wait_held() == at
    sim.resume()
    # a client that stopped polling for longer than STATUS_FRESH_S cannot date the push it finds: it asks
    poll(5)
    time.sleep(STATUS_FRESH_S + 0.2)
    queries, _ = poll(1)
    assert queries == 1
    # a malformed push (here from a peer holding the client password, on the run's status key, which
    # a second client also links to: peers do not route for each other) is rejected and counted, and a
    # query answers
    junk_ep = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    from tests.transport.test_trust import junk_peer_trust

    junk_trust = junk_peer_trust(find(run_id), out)
    with (
        zenoh.open(zenoh_config(listen=[junk_ep], connect=[], shm=False, trust=junk_trust)) as stranger,
        aosim.connect(run_id, endpoints=list(find(run_id)["endpoints"]) + [junk_ep], timeout_s=REPLY_GUARD_S) as other,
    ):
        junk = stranger.declare_publisher(f"aosim/{run_id}/status")
        for _ in range(10):
            other.status()
            time.sleep(0.1)
        for _ in range(20):
            junk.put(b"\x93not a status")
            time.sleep(0.01)
            assert sorted(st["process"] for st in other.status()) == expected
        assert other.malformed_pushes >= 1
        # pushes serve the client again once the junk stops: poll until five polls were not queries
        q0, polls = other.status_queries, 0
        deadline = time.monotonic() + HANG_GUARD_S
        while polls - (other.status_queries - q0) < 5 and polls < 100:
            assert time.monotonic() < deadline and proc.poll() is None, "pushes never served the client again"
            other.status()
            polls += 1
            time.sleep(0.1)
        assert other.status_queries - q0 <= polls // 2, f"{other.status_queries - q0} of {polls} polls were queries"


def test_exec_needs_a_fresh_authenticator(live_run):
    sim, proc, out, run_id = live_run
    ok = sim["recon"].exec("result = float(stage.params.gain) * 2", secret=SECRET)
    assert ok["result"] == 1.0
    with pytest.raises(AosimError, match="no authenticator"):
        sim.request("recon", "exec", code="result = 1")
    with pytest.raises(AosimError, match="wrong authenticator"):
        sim["recon"].exec("result = 1", secret="not the secret at all!!")
    nonce, ts = "n-replay-1", time.time()
    tag = mac(SECRET.encode(), exec_fields(run_id, "recon", "result = 2", nonce, ts))
    assert sim.request("recon", "exec", code="result = 2", nonce=nonce, ts=ts, mac=tag)["result"] == 2
    with pytest.raises(AosimError, match="replayed"):
        sim.request("recon", "exec", code="result = 2", nonce=nonce, ts=ts, mac=tag)
    old = time.time() - 3600
    with pytest.raises(AosimError, match="stale"):
        sim.request(
            "recon",
            "exec",
            code="result = 3",
            nonce="n-old",
            ts=old,
            mac=mac(SECRET.encode(), exec_fields(run_id, "recon", "result = 3", "n-old", old)),
        )
    # a request signed for another service does not work here
    with pytest.raises(AosimError, match="wrong authenticator"):
        sim.request("dm", "exec", code="result = 2", nonce="n-x", ts=ts, mac=tag)
    sim.stop()
    proc.wait(HANG_GUARD_S)
    audit = [json.loads(line) for f in sorted(out.glob("audit-*.jsonl")) for line in f.read_text().splitlines()]
    refused = [a["value"] for a in audit if a["verb"] == "exec-refused"]
    assert len(refused) >= 5
    assert "exec refused" in proc.stderr.read() or refused


def test_exec_is_off_unless_enabled(tmp_path):
    run_id = f"ctl-noexec-{os.getpid()}"
    proc = start_up(
        CTL,
        tmp_path,
        "--quiet",
        "--single-process",
        "--run-id",
        run_id,
        env={"AOSIM_EXEC_SECRET": SECRET, "AOSIM_CACHE": str(tmp_path / "c")},
    )
    with connected(proc, run_id, 5) as sim:
        with pytest.raises(AosimError, match="not enabled"):
            sim["recon"].exec("result = 1", secret=SECRET)
        ps = run_cli("ps", check=True).stdout.splitlines()
        assert ps[0].split()[:3] == ["RUN", "SERVICE", "ALIVE"]
        assert any(line.startswith(run_id) for line in ps[1:])
        sim.stop()
        proc.wait(HANG_GUARD_S)


@pytest.mark.netns
def test_client_on_another_host(tmp_path):
    """A run on host a (a network namespace), controlled by a client on host b over TCP with the run's
    credential (read from the registry, shared here); a stranger on host b without it cannot connect."""
    from tests import netns

    why = netns.available()
    if why:
        pytest.skip(f"two-host control test skipped: {why}")
    run_id = f"ctl-2h-{os.getpid()}"
    env = {**os.environ, "AOSIM_CACHE": str(tmp_path / "c"), "AOSIM_RUNTIME_DIR": str(tmp_path / "runs")}
    with netns.two_hosts("10.213.79") as ((ns_a, addr_a), (ns_b, addr_b)):
        proc = start_up(
            CTL,
            tmp_path / "out",
            "--quiet",
            "--single-process",
            "--run-id",
            run_id,
            "--set",
            f"bus.listen_address={addr_a}",
            env=env,
            prefix=["ip", "netns", "exec", ns_a],
        )
        try:
            # a hang guard: the wait ends when the run registers
            registered = wait_registered(proc, tmp_path / "runs", run_id, timeout_s=HANG_GUARD_S)
            endpoints = registered["endpoints"]
            assert all(addr_a in e for e in endpoints)
            script = (
                "import aosim, json, time\n"
                f"deadline = time.monotonic() + {HANG_GUARD_S}  # a guard: the wait follows the run coming up\n"
                "while True:\n"
                "    try:\n"
                f"        sim = aosim.connect({run_id!r}, endpoints={endpoints!r}, timeout_s=5)\n"
                "        if len(sim.services) == 5: break\n"
                "        sim.close()\n"
                "    except aosim.errors.AosimError: pass\n"
                "    assert time.monotonic() < deadline, 'the run never came up'\n"
                "    time.sleep(0.3)\n"
                f"sim.timeout_s = {REPLY_GUARD_S}  # once up, each request may wait as long as a loaded machine needs\n"
                "at = sim.pause(); held = sim.wait_held()\n"
                "sim['recon'].params.gain = 0.25\n"
                "print(json.dumps({'at': at, 'held': held, 'gain': sim['recon'].params.gain,\n"
                "                  'psf': list(sim['science.h'].psf.shape)}))\n"
                "sim.stop(); sim.close()\n"
            )
            # a stranger on host b without the credential (its own, empty registry) reaches no one:
            # it can neither stop nor forge; the run goes on and the client below still drives it
            stranger_env = {**env, "AOSIM_RUNTIME_DIR": str(tmp_path / "stranger-runs")}
            stranger = (
                "import sys\nfrom tests.transport.test_trust import _attacker, _forgeries, _refusal_wait_s\n"
                "import aosim\n"
                # how long to wait for links that must not come: from a session with the credential, on host b
                f"wait_s = _refusal_wait_s({endpoints!r}, {registered['client_credential']!r})\n"
                f"print(_attacker({run_id!r}, {endpoints!r}, None, _forgeries({run_id!r}), refusal_wait_s=wait_s))\n"
                "try:\n"
                f"    aosim.connect({run_id!r}, endpoints={endpoints!r}, timeout_s=wait_s).stop()\n"
                "except aosim.errors.AosimError as exc:\n"
                "    print('refused:', exc)\n"
            )
            r = subprocess.run(
                ["ip", "netns", "exec", ns_b, sys.executable, "-c", stranger],
                cwd=ROOT,
                env=stranger_env,
                capture_output=True,
                text=True,
                timeout=HANG_GUARD_S,
            )
            assert r.returncode == 0, r.stderr
            assert r.stdout.splitlines()[0] == "0" and "refused: could not open a session" in r.stdout, r.stdout
            client = subprocess.run(
                ["ip", "netns", "exec", ns_b, sys.executable, "-c", script],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
                timeout=HANG_GUARD_S,
            )
            assert client.returncode == 0, client.stderr
            got = json.loads(client.stdout.strip().splitlines()[-1])
            assert got["at"] == got["held"] and got["gain"] == 0.25 and len(got["psf"]) == 2
            proc.wait(HANG_GUARD_S)
            assert proc.returncode == 130
        finally:
            stop_process(proc)
