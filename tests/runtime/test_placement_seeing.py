"""The default run gives bit-identical PSFs and summaries wherever its services are placed:
(a) all stages in one process, (b) one process per service, (c) split between two network
namespaces ("hosts") joined by a veth pair, TCP between them and shared memory off."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from tests import netns
from tests.run_outputs import science_outputs
from tests.helpers import COMPOSE, HANG_GUARD_S, ROOT, run_cli

SEEING = COMPOSE / "seeing-8m.toml"
SHORT = ["--iterations", "12", "--set", "run.checkpoint_every=0"]


def physics(out_dir):
    """Everything a run computes, without wall-clock timings and placement labels."""
    return science_outputs(out_dir, out_dir)


def assert_same(a, b):
    sci_a, n_a, psf_a = a
    sci_b, n_b, psf_b = b
    assert n_a == n_b == 12
    assert sci_a == sci_b
    for name in psf_a:
        for x, y in zip(psf_a[name], psf_b[name]):
            assert x.dtype == y.dtype and np.array_equal(x, y), name


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    out = tmp_path_factory.mktemp("single")
    run_cli("up", SEEING, "--out", out, "--single-process", "--quiet", *SHORT, check=True, timeout=HANG_GUARD_S)
    return physics(out)


def test_one_process_per_service_is_identical(single, tmp_path):
    run_cli(
        "up",
        SEEING,
        "--out",
        tmp_path,
        "--quiet",
        "--run-id",
        f"seeing-mp-{os.getpid()}",
        *SHORT,
        check=True,
        timeout=HANG_GUARD_S,
    )
    assert_same(single, physics(tmp_path))


@pytest.mark.netns
def test_two_hosts_over_tls_is_identical(single, tmp_path):
    """Two hosts (network namespaces) over mutual TLS, with the run's credential given to both
    launchers (docs/security.md): the same physics as one process."""
    from aosim.transport.trust import Credential, save_credential
    from tests import pki

    why = netns.available() or pki.available()
    if why:
        pytest.skip(f"two-host test skipped: {why}")
    with netns.two_hosts() as ((ns_a, addr_a), (ns_b, addr_b)):
        certs = pki.make_pki(tmp_path / "pki", {"a": addr_a, "b": addr_b})
        save_credential(tmp_path / "credential.json", Credential.new())
        common = [
            "--set",
            f"hosts.a.address={addr_a}",
            "--set",
            f"hosts.b.address={addr_b}",
            "--set",
            "atmos.host=a",
            "--set",
            "science.host=b",
            "--set",
            "bus.port_base=7611",
            "--set",
            "bus.shm=false",
            "--run-id",
            f"seeing-2h-{os.getpid()}",
            "--quiet",
            *SHORT,
            "--credential",
            str(tmp_path / "credential.json"),
            "--set",
            "bus.tls=true",
            "--set",
            f"bus.tls_ca={certs}/ca.pem",
            "--set",
            f"bus.tls_certificate={certs}/{{host}}.pem",
            "--set",
            f"bus.tls_private_key={certs}/{{host}}.key",
        ]
        netns.launch_on_hosts({"a": ns_a, "b": ns_b}, SEEING, tmp_path, common, ROOT, timeout_s=HANG_GUARD_S)
    # summary.json is written by the first host's launcher, the science FITS where science ran
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert "atmos@a" in summary["run"]["placement"] and "science@b" in summary["run"]["placement"]
    assert_same(single, science_outputs(tmp_path / "a", tmp_path / "b"))
