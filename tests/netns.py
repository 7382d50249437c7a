"""Two "hosts" on one machine: network namespaces joined by a veth pair (root only).

Addresses live only inside the namespaces the test creates; everything is removed afterwards.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess

from tests.helpers import kill_process, start_up


def available() -> str | None:
    """None if namespaces can be made here, else the reason they cannot."""
    if os.geteuid() != 0:
        return "needs root for ip netns"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    probe = f"aosim-probe-{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args):
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@contextlib.contextmanager
def two_hosts(subnet: str = "10.213.77"):
    """Yield ((ns_a, addr_a), (ns_b, addr_b)); the namespaces and the veth pair are deleted after."""
    tag = f"{os.getpid() % 100000}"
    ns_a, ns_b = f"aosim-a-{tag}", f"aosim-b-{tag}"
    va, vb = f"aova{tag}", f"aovb{tag}"
    addr_a, addr_b = f"{subnet}.1", f"{subnet}.2"
    try:
        _ip("netns", "add", ns_a)
        _ip("netns", "add", ns_b)
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        _ip("link", "set", va, "netns", ns_a)
        _ip("link", "set", vb, "netns", ns_b)
        for ns, dev, addr in ((ns_a, va, addr_a), (ns_b, vb, addr_b)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield (ns_a, addr_a), (ns_b, addr_b)
    finally:
        for ns in (ns_a, ns_b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def launch_on_hosts(
    namespaces: dict[str, str],
    manifest,
    out_root,
    args: list[str],
    cwd,
    env: dict | None = None,
    timeout_s: float = 500.0,
) -> dict[str, tuple[str, str]]:
    """Run ``aosim up MANIFEST --out OUT_ROOT/HOST --host HOST *args`` in every network namespace
    (``{host: namespace}``) at once, wait for all, and assert each exited 0; returns {host: (stdout,
    stderr)}. ``timeout_s`` is a hang guard, not a speed limit."""
    procs = {
        host: start_up(
            manifest, out_root / host, "--host", host, *args, env=env, prefix=["ip", "netns", "exec", ns], cwd=cwd
        )
        for host, ns in namespaces.items()
    }
    logs = {}
    try:
        for host, p in procs.items():
            logs[host] = p.communicate(timeout=timeout_s)
    finally:
        for p in procs.values():
            kill_process(p)
    for host, p in procs.items():
        assert p.returncode == 0, f"host {host}: {logs[host]}"
    return logs
