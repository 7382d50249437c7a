"""The small things users hit (#19 item 6): ``--set`` takes every path an error prints; the progress
line counts loop iterations with calibration as its own phase, never shows "inf", and prints lines
when output is not a terminal; ``aosim ctl RUN status`` prints a table (``--json`` for JSON)."""

from __future__ import annotations

import io
import json
import os
import re

import pytest

from aosim.compose.manifest import load_manifest, override_parts
from aosim.errors import ManifestError
from aosim.runtime.progress import Progress
from tests.helpers import MANIFESTS, connected, run_cli, start_up


# (a bad override in the short form, a good value for the same key)
BAD_THEN_GOOD = [
    ("atmos.r0_m=0", "0.12"),
    ("atmos.layers.0.wind_speed_ms=-1", "5.0"),
    ("science.targets.0.wavelength_m=0", "2.2e-6"),
    ("science.targets.0.position_arcsec=[1]", "[1.0, 0.0]"),
    ('wfs.n_subaps="x"', "8"),
    ("run.dt_s=0", "0.001"),
    ("bus.window=0", "3"),
    ("hosts.local.address=3", '"127.0.0.1"'),
    ('atmos.impl="services.atmos:Nope"', '"services.atmos:Atmosphere"'),
    ('science.inputs.layers=["nope.layers"]', '["atmos.layers", "dm.surface@1"]'),
    ('wfs.inputs.layers=["atmos.layers", "dm.surface"]', '{ layers = ["atmos.layers", "dm.surface@1"] }'),
    ('dm.process="a b"', '"mirror"'),
]


@pytest.mark.parametrize("bad, good", BAD_THEN_GOOD, ids=[b.partition("=")[0] for b, _ in BAD_THEN_GOOD])
def test_set_accepts_the_path_the_error_printed(bad, good):
    with pytest.raises(ManifestError) as err:
        load_manifest("scao-8m", [bad])
    key = err.value.key
    m = load_manifest("scao-8m", [f"{key}={good}"])  # the printed path, as printed
    assert m.raw == load_manifest("scao-8m", [f"{short_form(key)}={good}"]).raw


def short_form(key: str) -> str:
    """services.atmos.params.layers[0].x -> atmos.layers.0.x (the form --set took before)."""
    key = re.sub(r"\[(\d+)\]", r".\1", key)
    if key.startswith("services."):
        name, _, rest = key.removeprefix("services.").partition(".")
        key = name + ("." + rest.removeprefix("params.") if rest else "")
    return key


def test_override_paths_in_both_forms():
    raw = load_manifest("scao-8m").raw
    assert override_parts(raw, "services.atmos.params.layers[0].height_m") == [
        "atmos",
        "params",
        "layers",
        "0",
        "height_m",
    ]
    assert override_parts(raw, "services[1].params.n_subaps") == ["wfs", "params", "n_subaps"]
    assert override_parts(raw, "atmos.layers.0.height_m") == ["atmos", "layers", "0", "height_m"]
    assert override_parts(raw, "services.nosuch.x") == ["services", "nosuch", "x"]  # left for the error
    m = load_manifest("scao-8m", ["services[1].params.n_subaps=8", "services.atmos.params={ r0_m = 0.2 }"])
    assert m.service("wfs").params.n_subaps == 8 and m.service("atmos").params.r0_m == 0.2


def test_check_cli_takes_the_printed_path(cli):
    bad = cli("check", "scao-8m", "--set", "services.atmos.params.r0_m=0")
    assert bad.returncode == 2 and "services.atmos.params.r0_m: expected a value > 0" in bad.stderr
    assert cli("check", "scao-8m", "--set", "services.atmos.params.r0_m=0.1").returncode == 0


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_progress_phases_rates_and_lines_off_a_terminal():
    clock, out = Clock(), io.StringIO()
    bar = Progress("run", 110, stream=out, calibration=10, clock=clock)
    for done in range(1, 111):  # one iteration every 0.25 s
        clock.t += 0.25
        bar.update(done)
    lines = out.getvalue().splitlines()
    assert lines[0] == "[run] calibration 1/10       -- it/s  ETA     -- s"  # a phase's first line
    assert lines[1] == "[run] calibration 10/10      4.0 it/s  done"  # its closing line
    assert lines[2].startswith("[run] 0/100 ")  # the loop starts
    assert lines[-1].startswith("[run] 100/100 ") and "4.0 it/s" in lines[-1]
    assert "inf" not in out.getvalue() and "0.0 it/s" not in out.getvalue()
    assert len(lines) == 2 + 1 + 25 / Progress.PLAIN_EVERY_S  # calibration took 2.5 s
    loop = [ln for ln in lines if "calibration" not in ln]
    # the loop takes 25 s: its first line, one every 5 s while it runs, and the last
    assert len(loop) == 1 + 25 / Progress.PLAIN_EVERY_S
    assert "ETA   20.0 s" in loop[1]  # 20 of 100 at 4 it/s


def test_progress_prints_nothing_new_without_iterations():
    clock, out = Clock(), io.StringIO()
    bar = Progress("run", 50, stream=out, clock=clock)
    for _ in range(100):  # a run that has not finished an iteration yet (distributed)
        clock.t += 1.0
        bar.update(0)
    assert out.getvalue() == ""
    bar.update(1)
    clock.t += 1.0
    bar.update(1)  # nothing new: no line
    assert out.getvalue().splitlines() == ["[run] 1/50       -- it/s  ETA     -- s"]


def test_up_shows_calibration_then_loop_when_not_a_terminal(tmp_path):
    done = run_cli(
        "up",
        MANIFESTS / "ctl.toml",
        "--single-process",
        "--out",
        tmp_path / "out",
        "--iterations",
        8,
        "--set",
        "recon.method=mvm",
        "--set",
        f"recon.cache_dir={tmp_path / 'cache'}",
        check=True,
    )
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("[rt-ctl]")]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    calibration = summary["run"]["calibration_iterations"]
    assert calibration > 0
    assert lines[0].startswith("[rt-ctl] calibration 1/") and lines[0].endswith("-- it/s  ETA     -- s")
    assert "[rt-ctl] 0/8       -- it/s  ETA     -- s" in lines  # the loop starts when calibration ends
    assert any(
        ln.startswith(f"[rt-ctl] calibration {calibration}/{calibration} ") and ln.endswith("done") for ln in lines
    )
    assert lines[-1].startswith("[rt-ctl] 8/8 ")
    assert "inf" not in done.stderr


def test_ctl_status_prints_a_table_and_json(tmp_path):
    run_id = f"surface-status-{os.getpid()}"
    proc = start_up(
        MANIFESTS / "ctl.toml",
        tmp_path / "out",
        "--quiet",
        "--single-process",
        "--run-id",
        run_id,
        env={"AOSIM_CACHE": str(tmp_path / "cache")},
    )
    with connected(proc, run_id, 5) as sim:
        at = sim.pause()
        sim.wait_held()
        table = run_cli("ctl", run_id, "status", check=True).stdout.splitlines()
        assert table[0].split() == ["PROCESS", "SERVICES", "PHASE", "ITERATION", "RATE_HZ", "HELD", "HOLD_AT"]
        row = table[1].split()
        assert row[1] == "atmos+wfs+recon+dm+science" and row[5] == "yes" and row[6] == str(at)
        status = json.loads(run_cli("ctl", run_id, "status", "--json", check=True).stdout)
        assert status[0]["held"] and status[0]["iteration"] == at
        calibration = status[0]["iteration"] - status[0]["loop_iteration"]
        phase, shown = row[2], row[3]
        if at < calibration:
            assert (phase, shown) == ("calibration", f"{at}/{calibration}")
        else:
            assert (phase, shown) == ("loop", f"{at - calibration}/{status[0]['iterations'] - calibration}")
