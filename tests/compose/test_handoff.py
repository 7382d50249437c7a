"""What a worker imports (issue #19 item 4, docs/startup.md): the launcher validates the manifest and
hands each worker its process's part, so a worker imports its own stages' code only, and validating a
shipped manifest imports none of scipy, astropy, pyfftw or numba (the stages import them where they use them).

Each check runs in a fresh interpreter, since what a module imports shows only in a process that had
not imported it yet.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from aosim.compose.handoff import part_file, process_part, read_part, write_parts
from aosim.compose.manifest import load_manifest

HEAVY = ("scipy", "astropy", "pyfftw", "matplotlib", "rerun", "numba")


def fresh(code: str) -> dict:
    """Run ``code`` in a new interpreter; it prints one JSON value, returned."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_part_keeps_its_own_stages_and_only_the_wiring_of_the_others():
    m = load_manifest("scao-8m")
    part = process_part(m, "recon")
    assert [s.name for s in part.services] == [s.name for s in m.services]
    for s, whole in zip(part.services, m.services):
        assert (s.inputs, s.process, s.host, s.seed_name) == (whole.inputs, whole.process, whole.host, whole.seed_name)
        if s.process == "recon":
            assert s.cls is whole.cls and s.params == whole.params
        else:
            assert s.cls is None and s.params is None
    assert part.order == m.order and part.specs == m.specs and part.run == m.run and part.bus == m.bus
    assert m.service("atmos").cls is not None  # the launcher's manifest is not changed
    with pytest.raises(KeyError):
        process_part(m, "nobody")


def test_validating_a_shipped_manifest_imports_no_heavy_library():
    got = fresh(
        "import sys; from aosim.compose.manifest import load_manifest; from aosim.compose.plan import "
        "compile_plan; import aosim.runtime.launcher, aosim.runtime.worker; compile_plan(load_manifest('scao-8m')); "
        f"import json; print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    )
    assert got == []


@pytest.mark.parametrize("process, stage, heavy", [("atmos", "atmos", []), ("science", "science", [])])
def test_a_worker_imports_only_its_own_stage(tmp_path, process, stage, heavy):
    m = load_manifest("scao-8m")
    write_parts(m, list(m.processes), tmp_path)
    got = fresh(
        f"import sys, json; from aosim.compose.handoff import read_part, part_file; "
        f"p = read_part(part_file({str(tmp_path)!r}, {process!r})); "
        "print(json.dumps([sorted({k.split('.')[2] for k in sys.modules if k.startswith('aosim.services.')}), "
        f"[m for m in {HEAVY!r} if m in sys.modules], p.service({stage!r}).cls.__name__]))"
    )
    assert got[0] == [stage]
    assert got[1] == heavy
    assert got[2] == m.service(stage).cls.__name__


def test_a_part_read_back_is_the_part_written(tmp_path):
    m = load_manifest("scao-8m")
    write_parts(m, ["wfs"], tmp_path)
    back = read_part(part_file(tmp_path, "wfs"))
    assert back.service("wfs").params == m.service("wfs").params
    assert back.service("dm").cls is None
    part_file(tmp_path, "bad").write_bytes(b"\x80\x05N.")  # a pickle, but not a part
    with pytest.raises(ValueError, match="not a manifest part"):
        read_part(part_file(tmp_path, "bad"))


def test_the_classes_made_for_shards_travel_in_a_part(tmp_path):
    """A sharded service's members and gather have classes made at validation (aosim.compose.shards),
    in no module's namespace: a part pickles them as the calls that make them again."""
    m = load_manifest("compose/paper-scaling.toml", ["wfs1.shards=2", "wfs1.1.process=other"])
    write_parts(m, list(m.processes), tmp_path)
    member, gather = m.service("wfs1.1"), m.service("wfs1")
    got = fresh(
        f"import json; from aosim.compose.handoff import read_part, part_file; "
        f"a = read_part(part_file({str(tmp_path)!r}, 'other')).service('wfs1.1'); "
        f"g = read_part(part_file({str(tmp_path)!r}, {gather.process!r})).service('wfs1'); "
        "print(json.dumps([a.cls.__qualname__, a.cls.parent.__name__, a.cls.shard.index, "
        "g.cls.__qualname__, sorted(g.cls.whole_specs), a.params == a.params]))"
    )
    assert got == [
        member.cls.__qualname__,
        member.cls.parent.__name__,
        member.cls.shard.index,
        gather.cls.__qualname__,
        sorted(gather.cls.whole_specs),
        True,
    ]
