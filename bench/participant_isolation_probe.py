"""Feasibility probe for issue #17 item 2: can each participant's keys be put on by that participant
only, with Zenoh's own mechanisms (per-participant TLS certificates, mutual TLS on every link, access
control with ``cert_common_names`` subjects), and at what cost?

Standalone against the installed zenoh (no aosim runtime; only ``aosim.transport.bus.free_ports``).
Certificates are made with the ``cryptography`` package.

``acl``   (question a) three peers A, B, C in a full mesh over mutual TLS on loopback: A accepts both
          of its links, C opens both of its, B opens one and accepts one. Each peer puts on its own key
          and forges a put on each other's; every peer reports what it received, and the
          ``auth_identifier`` of each of its links. Two policies: ``deny`` (default deny, per-CN allow
          rules) and ``allow`` (default allow, a deny rule per owner for every other CN). Also a fourth
          peer D with a certificate of the same CA but a CN no rule names.
``shm``   (question b) round trips of 10 kB and 1 MB frames between two processes (an echo peer in a
          subprocess), put through a Zenoh SHM buffer as aosim's Bus does, over tcp/ and over tls/
          (mutual TLS, with and without the access control of ``acl``); reports whether the received
          payload is an SHM buffer (``ZBytes.as_shm()``).
``log``   (question c) what a denied put leaves behind: runs one denied put with RUST_LOG=debug in a
          subprocess and prints the zenoh log lines that mention it.
``metrics`` (question c, again) Zenoh's own metrics in the admin space (``@/<zid>/peer/metrics``)
          after seven puts that access control denies.

Run: .venv/bin/python bench/participant_isolation_probe.py acl|shm|log|metrics|all [--n 500]

Measured (2026-12-17, eclipse-zenoh 1.10.2, this 2-core machine shared with other sessions, load 4-7):

* a: ``auth_identifier`` is the peer's CN on every link, opened and accepted alike, and the ACL's
  ``cert_common_names`` subjects match on both: with default deny + per-CN allow rules, each of A, B,
  C received from the other two exactly their puts on their own keys; every forgery was dropped; D
  (CN that no rule names) got nothing through and received nothing. With default allow + per-owner
  deny rules the three are isolated too, but D's puts pass everywhere (a CN no rule names is allowed).
* b: SHM is used over tls/ links as over tcp/ (``as_shm()`` on 450/450 received samples, both ways).
  Round trip (median of 3 alternating blocks of 400): 10 kB SHM tcp 381 us, tls 404 us, tls + ACL
  457 us (blocks 329-477: within the spread); 1 MB SHM tcp 682 us, tls 665 us, tls + ACL 660 us; without
  SHM 1 MB tcp 3.3 ms, tls 7.4 ms (encryption: only frames that leave the host go without SHM).
* c: a denied put is dropped silently: no callback, no counter (the admin space has no ACL
  statistics), and the only trace is a TRACE-level log line of
  ``zenoh::net::routing::interceptor::access_control`` ("... CertCommonName(B) ... is unauthorized to
  Put (ingress) on probe/A/forged"), which is also written, one line per message, for every allowed
  message: not usable to count in a run. Nothing at DEBUG.
* c, again (2026-12-18, ``metrics``): the admin space has a metrics key, ``@/<zid>/peer/metrics``
  (gzip, Prometheus text), where Zenoh counts dropped messages by reason, access control among them,
  when it is built with its ``stats`` feature. The PyPI wheel of eclipse-zenoh 1.10.2 is not: after 7
  denied puts (0 delivered) the text holds only ``zenoh_build_info``. A count of what access control
  drops needs a Zenoh built with ``stats`` (not something aosim can switch on).
* d: the ``cryptography`` package makes the CA and 6 certificates (EC P-256) in 0.3-0.4 s.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from aosim.transport.bus import free_ports  # noqa: E402

MESSAGES_NOT_PUT = [
    "declare_subscriber",
    "declare_queryable",
    "query",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


# --------------------------------------------------------------------------------------------- PKI
def make_pki(folder: Path, names: list[str]) -> dict[str, tuple[str, str]]:
    """A CA and one certificate per name (CN = name, subjectAltName 127.0.0.1): aosim's own
    :func:`aosim.transport.pki.make_run_pki`, so the probe checks the certificates a run uses.
    Returns {name: (cert path, key path)} and 'ca' -> (ca.pem, "")."""
    from aosim.transport.pki import make_run_pki

    return make_run_pki(folder, names, "127.0.0.1")


# ------------------------------------------------------------------------------------------ config
def config(
    listen: list[str], connect: list[str], shm: bool, tls: tuple[str, str, str] | None, acl: dict | None
) -> zenoh.Config:
    """aosim's peer configuration (bus.zenoh_config) plus mutual TLS and access control."""
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("transport/shared_memory/enabled", "true" if shm else "false")
    if tls is not None:
        ca, cert, key = tls
        c.insert_json5(
            "transport/link/tls",
            json.dumps(
                {
                    "root_ca_certificate": ca,
                    "listen_private_key": key,
                    "listen_certificate": cert,
                    "enable_mtls": True,
                    "connect_private_key": key,
                    "connect_certificate": cert,
                    "verify_name_on_connect": True,
                }
            ),
        )
    if acl is not None:
        c.insert_json5("access_control", json.dumps(acl))
    return c


def acl_policy(kind: str, owners: list[str], prefix: str = "probe") -> dict:
    """Access control of every peer: each owner's keys ``prefix/<owner>/**`` take puts from that
    CN only. ``deny``: default deny, allow rules (everything but put/delete on ``**`` for every known
    CN, put/delete on the own keys for each). ``allow``: default allow, per owner a deny rule on its
    keys for every other CN."""
    subjects = [{"id": f"cn-{o}", "cert_common_names": [o]} for o in owners]
    if kind == "deny":
        rules = [
            {
                "id": "not-put",
                "permission": "allow",
                "flows": ["ingress", "egress"],
                "messages": MESSAGES_NOT_PUT,
                "key_exprs": ["**"],
            },
            {
                "id": "put-out",
                "permission": "allow",
                "flows": ["egress"],
                "messages": ["put", "delete"],
                "key_exprs": ["**"],
            },
        ]
        policies = [{"rules": ["not-put", "put-out"], "subjects": [s["id"] for s in subjects]}]
        for o in owners:
            rules.append(
                {
                    "id": f"own-{o}",
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["put", "delete"],
                    "key_exprs": [f"{prefix}/{o}/**"],
                }
            )
            policies.append({"rules": [f"own-{o}"], "subjects": [f"cn-{o}"]})
        return {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }
    rules, policies, subj = [], [], []
    for o in owners:
        others = [x for x in owners if x != o]
        subj.append({"id": f"not-{o}", "cert_common_names": others})
        rules.append(
            {
                "id": f"others-of-{o}",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": [f"{prefix}/{o}/**"],
            }
        )
        policies.append({"rules": [f"others-of-{o}"], "subjects": [f"not-{o}"]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subj, "policies": policies}


# ---------------------------------------------------------------------------------------------- acl
def probe_acl(kind: str, pki, folder: Path) -> dict:
    names = ["A", "B", "C"]
    ports = free_ports(4)
    ep = {n: f"tls/127.0.0.1:{p}" for n, p in zip(names + ["D"], ports)}
    ca = pki["ca"][0]
    acl = acl_policy(kind, names)
    sessions, got, locks = {}, {n: [] for n in names + ["D"]}, threading.Lock()
    subs = []
    for i, n in enumerate(names):
        sessions[n] = zenoh.open(config([ep[n]], [ep[m] for m in names[:i]], False, (ca, *pki[n]), acl))
    # D: a certificate of the run's CA whose CN no rule names; it connects to all three
    sessions["D"] = zenoh.open(config([ep["D"]], [ep[m] for m in names], False, (ca, *pki["D"]), acl))
    for n, s in sessions.items():

        def cb(sample, n=n):
            with locks:
                got[n].append((str(sample.key_expr), sample.payload.to_string()))

        subs.append(s.declare_subscriber("probe/**", cb))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(len(list(s.info.peers_zid())) < 3 for s in sessions.values()):
        time.sleep(0.05)
    peers = {n: len(list(s.info.peers_zid())) for n, s in sessions.items()}
    links = {
        n: sorted(f"{lk.src}->{lk.dst} id={lk.auth_identifier}" for lk in s.info.links()) for n, s in sessions.items()
    }
    # fences: own-key puts, repeated until every peer has heard every other's (declarations propagated)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for n in names:
            sessions[n].put(f"probe/{n}/fence", f"from={n} fence")
        time.sleep(0.2)
        with locks:
            if all(
                {k for k, _ in got[r] if k.endswith("fence")} >= {f"probe/{m}/fence" for m in names if m != r}
                for r in names
            ):
                break
    with locks:
        for v in got.values():
            v.clear()
    # the experiment: everyone (D too) puts on every owner's key, then a fence on its own key
    for n in names + ["D"]:
        for o in names:
            sessions[n].put(f"probe/{o}/x", f"from={n}")
    for n in names:
        sessions[n].put(f"probe/{n}/end", f"from={n} end")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with locks:
            if all(
                {k for k, _ in got[r] if k.endswith("end")} >= {f"probe/{m}/end" for m in names if m != r}
                for r in names
            ):
                break
        time.sleep(0.05)
    time.sleep(0.5)  # D's puts travel on other links than the fences: give them time too
    with locks:
        received = {r: sorted(p for k, p in got[r] if k.endswith("/x")) for r in got}
        keys_from = {r: sorted(f"{k}<-{p}" for k, p in got[r] if k.endswith("/x")) for r in got}
    for s in subs:
        s.undeclare()
    for s in sessions.values():
        s.close()
    # expected at receiver r (A, B, C): from each other participant its put on its own key only; a
    # session's own puts reach its own subscribers locally (no link, no access control): left out
    expected = {r: sorted(f"probe/{m}/x<-from={m}" for m in names if m != r) for r in names}
    verdict = {}
    for r in names:
        named = [x for x in keys_from[r] if not x.endswith((f"from={r}", "from=D"))]
        from_d = [x for x in keys_from[r] if x.endswith("from=D")]
        verdict[r] = {
            "from_other_participants": named,
            "expected": expected[r],
            "participants_isolated": named == expected[r],
            "from_D_(CN_no_rule_names)": from_d,
        }
    return {"policy": kind, "peers": peers, "links": links, "verdict": verdict, "D_received": received["D"]}


# ---------------------------------------------------------------------------------------------- shm
ECHO = r"""
import json, sys, time, zenoh
sys.path.insert(0, sys.argv[1])
from bench.participant_isolation_probe import config
cfg = json.loads(sys.argv[2])
s = zenoh.open(config(cfg["listen"], [], cfg["shm"], cfg["tls"], cfg["acl"]))
pub = s.declare_publisher("probe/E/pong")
shm_seen = {"n": 0, "shm": 0}
def cb(sample):
    shm_seen["n"] += 1
    if sample.payload.as_shm() is not None:
        shm_seen["shm"] += 1
    pub.put(sample.payload)
sub = s.declare_subscriber("probe/P/ping", cb)
print("ready", flush=True)
sys.stdin.readline()
print(json.dumps(shm_seen), flush=True)
s.close()
"""


def probe_shm(pki, n: int, folder: Path) -> list[dict]:
    rows = []
    ca = pki["ca"][0]
    acl = acl_policy("deny", ["P", "E"])
    variants = [
        ("tcp", True, None),
        ("tls", True, None),
        ("tls", True, acl),
        ("tcp", False, None),
        ("tls", False, None),
    ]
    for size in (10_000, 1_000_000):
        res: dict[int, list] = {i: [] for i in range(len(variants))}
        shm_flags: dict[int, tuple] = {}
        for rnd in range(3):  # alternate the variants, so that the machine's load drifts over all alike
            order = list(range(len(variants))) if rnd % 2 == 0 else list(reversed(range(len(variants))))
            for i in order:
                scheme, shm, a = variants[i]
                r = one_shm_block(scheme, shm, a, pki, ca, size, n)
                res[i].append(r["median_us"])
                shm_flags[i] = (r["ping_as_shm"], r["pong_as_shm"])
        for i, (scheme, shm, a) in enumerate(variants):
            rows.append(
                {
                    "size": size,
                    "link": scheme + (" + mTLS" if scheme == "tls" else ""),
                    "acl": a is not None,
                    "shm_enabled": shm,
                    "received_as_shm(echo, back)": shm_flags[i],
                    "rtt_us_median_of_blocks": statistics.median(res[i]),
                    "blocks": [round(x) for x in res[i]],
                }
            )
    return rows


def one_shm_block(scheme, shm, acl, pki, ca, size, n) -> dict:
    port = free_ports(1)[0]
    ep = f"{scheme}/127.0.0.1:{port}"
    tls_e = (ca, *pki["E"]) if scheme == "tls" else None
    tls_p = (ca, *pki["P"]) if scheme == "tls" else None
    echo = subprocess.Popen(
        [sys.executable, "-c", ECHO, str(ROOT), json.dumps({"listen": [ep], "shm": shm, "tls": tls_e, "acl": acl})],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert echo.stdout.readline().strip() == "ready"
    s = zenoh.open(config([], [ep], shm, tls_p, acl))
    back = threading.Event()
    pong_shm = {"n": 0, "shm": 0}

    def on_pong(sample):
        pong_shm["n"] += 1
        if sample.payload.as_shm() is not None:
            pong_shm["shm"] += 1
        back.set()

    sub = s.declare_subscriber("probe/E/pong", on_pong)
    pub = s.declare_publisher(
        "probe/P/ping", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )
    provider = zenoh.shm.ShmProvider.default_backend(64 << 20) if shm else None
    data = os.urandom(size)
    times = []
    try:
        deadline = time.monotonic() + 60
        while not list(s.info.peers_zid()) and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(n + 50):  # the first 50: declarations still propagating
            back.clear()
            t0 = time.perf_counter()
            if provider is not None:  # as aosim.transport.bus.Bus.put does
                buf = provider.alloc(size, policy=zenoh.shm.BlockOn(zenoh.shm.GarbageCollect()))
                buf[:] = data
                pub.put(buf)
            else:
                pub.put(data)
            if not back.wait(10):
                continue  # the first puts may go before the echo's subscriber is known
            if i >= 50:
                times.append((time.perf_counter() - t0) * 1e6)
    finally:
        sub.undeclare()
        pub.undeclare()
        s.close()
        out, _ = echo.communicate("\n", timeout=60)
    ping = json.loads(out.strip().splitlines()[-1])
    return {
        "median_us": statistics.median(times) if times else float("nan"),
        "ping_as_shm": f"{ping['shm']}/{ping['n']}",
        "pong_as_shm": f"{pong_shm['shm']}/{pong_shm['n']}",
    }


# ---------------------------------------------------------------------------------------------- log
LOGGER = r"""
import sys, time, zenoh
sys.path.insert(0, sys.argv[1])
from bench.participant_isolation_probe import config, acl_policy, make_pki
from aosim.transport.bus import free_ports
from pathlib import Path
zenoh.init_log_from_env_or("debug")
pki = make_pki(Path(sys.argv[2]), ["A", "B"])
ca = pki["ca"][0]
acl = acl_policy("deny", ["A", "B"])
ep = f"tls/127.0.0.1:{free_ports(1)[0]}"
a = zenoh.open(config([ep], [], False, (ca, *pki["A"]), acl))
b = zenoh.open(config([], [ep], False, (ca, *pki["B"]), acl))
got = []
sub = a.declare_subscriber("probe/**", lambda s: got.append(str(s.key_expr)))
while not list(b.info.peers_zid()):
    time.sleep(0.05)
time.sleep(1.0)
print("=== PROBE: B puts on A's key (denied at A's ingress)", flush=True)
b.put("probe/A/forged", b"x")
b.put("probe/B/own", b"y")
time.sleep(1.0)
print("=== PROBE: A received", got, flush=True)
sub.undeclare(); a.close(); b.close()
"""


def probe_log(folder: Path) -> list[str]:
    env = {
        **os.environ,
        "RUST_LOG": os.environ.get("PROBE_RUST_LOG", "zenoh::net::routing::interceptor=trace,zenoh=info"),
    }
    r = subprocess.run(
        [sys.executable, "-c", LOGGER, str(ROOT), str(folder / "log-pki")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    lines = (r.stdout + r.stderr).splitlines()
    start = next((i for i, ln in enumerate(lines) if "=== PROBE: B puts" in ln), 0)
    return [ln for ln in lines[start:] if "forged" in ln or "PROBE" in ln or "Denied" in ln or "deny" in ln.lower()]


def probe_metrics(n: int = 7) -> str:
    """Zenoh's own metrics after ``n`` puts that access control denies: the admin space's
    ``@/<zid>/<mode>/metrics`` (gzip, Prometheus text). Zenoh counts drops per reason there
    (access control among them) only when built with its ``stats`` feature."""
    import gzip

    from aosim.transport.bus import free_ports

    port = free_ports(1)[0]
    deny = {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {"id": "r", "permission": "deny", "flows": ["ingress"], "messages": ["put"], "key_exprs": ["probe/**"]}
        ],
        "subjects": [{"id": "all"}],
        "policies": [{"rules": ["r"], "subjects": ["all"]}],
    }
    a_cfg = config([f"tcp/127.0.0.1:{port}"], [], False, None, deny)
    a_cfg.insert_json5("adminspace", json.dumps({"enabled": True, "permissions": {"read": True, "write": False}}))
    a = zenoh.open(a_cfg)
    b = zenoh.open(config([], [f"tcp/127.0.0.1:{port}"], False, None, None))
    got: list[str] = []
    sub = a.declare_subscriber("probe/**", lambda sample: got.append(str(sample.key_expr)))
    try:
        while not list(b.info.peers_zid()):
            time.sleep(0.02)
        for _ in range(n):
            b.put("probe/forged", b"x")
        time.sleep(0.5)  # what a delivered put would need here; the point is the metrics text below
        texts = []
        for reply in a.get(f"@/{a.info.zid()}/**", timeout=5):
            if reply.ok is not None and str(reply.ok.key_expr).endswith("/metrics"):
                raw = bytes(reply.ok.payload.to_bytes())
                texts.append(gzip.decompress(raw).decode() if raw[:2] == b"\x1f\x8b" else raw.decode())
        return f"delivered {len(got)} of {n} denied puts; metrics:\n" + "\n".join(texts)
    finally:
        sub.undeclare()
        b.close()
        a.close()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["acl", "shm", "log", "metrics", "all"])
    ap.add_argument("--n", type=int, default=500, help="round trips per block (shm)")
    args = ap.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="isolation-probe-"))
    t0 = time.perf_counter()
    pki = make_pki(folder, ["A", "B", "C", "D", "P", "E"])
    print(f"PKI (CA + 6 certificates, cryptography): {(time.perf_counter() - t0) * 1e3:.1f} ms")
    print(f"zenoh {zenoh.__version__ if hasattr(zenoh, '__version__') else ''} load average {os.getloadavg()}")
    if args.what in ("acl", "all"):
        for kind in ("deny", "allow"):
            print(json.dumps(probe_acl(kind, pki, folder), indent=1))
    if args.what in ("shm", "all"):
        for row in probe_shm(pki, args.n, folder):
            print(json.dumps(row))
    if args.what in ("log", "all"):
        print("\n".join(probe_log(folder)))
    if args.what in ("metrics", "all"):
        print(probe_metrics())
    print(f"load average at the end {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
