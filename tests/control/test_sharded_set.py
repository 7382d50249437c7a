"""Live control of a sharded service: a parameter set on the service reaches every member.

A sharded service (``shards = N``) runs as N members, which compute, and a gather, which publishes.
Before this, ``set wfs.read_noise_e`` reached only the gather (and was refused there: it declared no live
parameters), so the members went on with the old value. Real processes and bus: one ``aosim up`` with
the WFS in two shards, a client attached to it.
"""

from __future__ import annotations

import numpy as np
import pytest

from aosim.errors import AosimError
from tests.helpers import COMPOSE, connected, start_up

SCAO = COMPOSE / "scao-8m.toml"


@pytest.fixture
def sharded_run(tmp_path):
    run_id = f"sharded-set-{tmp_path.name}"
    proc = start_up(
        SCAO,
        tmp_path / "out",
        "--quiet",
        "--single-process",
        "--run-id",
        run_id,
        "--iterations",
        "100000000",
        "--set",
        "wfs.shards=2",
    )
    # atmos, wfs.0, wfs.1, the gather wfs, recon, dm, science
    with connected(proc, run_id, 7) as sim:
        yield sim


def test_a_parameter_set_on_a_sharded_service_reaches_every_member(sharded_run):
    sim = sharded_run
    assert sim.shard_members("wfs") == ["wfs.0", "wfs.1"]
    before = sim.request("wfs.0", "get", path="read_noise_e")
    new = float(before) + 2.5
    reply = sim["wfs"].set("read_noise_e", new)
    assert reply["members"] == ["wfs.0", "wfs.1"]
    for name in ("wfs.0", "wfs.1", "wfs"):
        assert sim.request(name, "get", path="read_noise_e") == pytest.approx(new), name
    assert sim["wfs"].get("read_noise_e") == pytest.approx(new)
    # a member is addressed by its own name (the CLI's `ctl set wfs.1.read_noise_e V` goes this way)
    sim["wfs.1"].set("read_noise_e", new + 1.0)
    assert sim.request("wfs.1", "get", path="read_noise_e") == pytest.approx(new + 1.0)
    assert sim.request("wfs.0", "get", path="read_noise_e") == pytest.approx(new)


def test_an_array_of_a_sharded_service_is_refused_with_the_members_named(sharded_run):
    sim = sharded_run
    part = sim.request("wfs.0", "get", path="reference")
    with pytest.raises(AosimError, match=r"sharded into \['wfs.0', 'wfs.1'\].*wfs.0.reference"):
        sim["wfs"].set("reference", np.zeros_like(part))
    # a member's own part is set on that member
    sim["wfs.0"].set("reference", np.zeros_like(part))
    assert np.all(sim.request("wfs.0", "get", path="reference") == 0)
