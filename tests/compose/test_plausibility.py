"""Everything refusable is refused before start, in one line with exit 2 (issue #17 item 3), and
`aosim check` never prints a traceback: the issue's cases one by one, then a fuzz of random and
mutated manifests and ``--set`` values (fixed seed)."""

from __future__ import annotations

import copy
import math
import random
import subprocess
import sys
import tomllib

import pytest

from aosim.cli import check_manifest
from aosim.errors import AosimError, ManifestError
from tests.helpers import HANG_GUARD_S, ROOT, run_cli

SCAO = ROOT / "compose" / "scao-8m.toml"
MANIFESTS = sorted((ROOT / "compose").glob("*.toml")) + sorted((ROOT / "tests" / "manifests").glob("*.toml"))

# (override, key named in the message, words of the message); each alone refused by `aosim check`
ISSUE_CASES = [
    ("shared.telescope_diameter_m=1e-9", "telescope_diameter_m", "telescope diameter"),
    ("science.targets.0.wavelength_m=1e-30", "targets.0.wavelength_m", "wavelength in metres"),
    ("run.seed=-5", "run.seed", "seed from 0"),
    ("atmos.L0_m=inf", "L0_m", "finite number"),
    ("shared.pupil_pixels=100000", "pupil_pixels", "GiB is available"),
    ("science.targets.0.wavelength_m=1.65", "targets.0.wavelength_m", "µm given as metres?"),
    ("atmos.r0_m=16", "r0_m", "Fried parameter from 1 cm to 1 m at 500 nm"),
    ("run.iterations=100", "exposure_start", "exposure start below run.iterations"),
    ("run.iterations=0", "run.iterations", "iteration count from 1"),
    ("atmos.layers.0.wind_speed_ms=150", "wind_speed_ms", None),  # allowed: 0.3 m per step
    ("atmos.r0_m=0.05", "pupil_pixels", "phase pixels no larger than r0"),  # 6.25 cm pixels
]


@pytest.mark.parametrize("override,key,words", ISSUE_CASES, ids=[c[0] for c in ISSUE_CASES])
def test_the_issues_inputs_are_refused_before_start(override, key, words):
    if words is None:
        check_manifest(SCAO, [override])
        return
    with pytest.raises(ManifestError) as info:
        check_manifest(SCAO, [override])
    msg = str(info.value)
    assert key in info.value.key and words in msg and "\n" not in msg, msg


def test_implausible_values_run_when_allowed_but_impossible_ones_never():
    check_manifest(SCAO, ["atmos.r0_m=16"], allow_implausible=True)
    check_manifest(SCAO, ["run.iterations=3"], allow_implausible=True)  # no long exposure: on purpose
    check_manifest(
        SCAO,
        ["shared.telescope_diameter_m=0.04", "shared.pupil_pixels=128", "wfs.pixel_scale_arcsec=10"],
        allow_implausible=True,
    )
    for override in (
        "science.targets.0.wavelength_m=1e-30",
        "shared.telescope_diameter_m=1e-9",
        "run.seed=-5",
        "shared.pupil_pixels=100000",
    ):
        with pytest.raises(ManifestError):
            check_manifest(SCAO, [override], allow_implausible=True)


def test_check_and_up_refuse_with_exit_2_and_one_line(tmp_path):
    r = run_cli("check", SCAO, "--set", "shared.pupil_pixels=100000", timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = run_cli("up", SCAO, "--out", tmp_path / "o", "--set", "atmos.r0_m=16", "--quiet", timeout=HANG_GUARD_S)
    assert r.returncode == 2 and "--allow-implausible" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()  # refused before the output folder was made


def test_up_refuses_an_output_folder_without_room(tmp_path):
    """A 1 MiB tmpfs cannot hold scao-8m's FITS files at a 4096² PSF: refused before start."""
    import os

    if os.geteuid() != 0:
        pytest.skip("needs root to mount a small tmpfs")
    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(small)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        with pytest.raises(ManifestError, match="GiB free for the FITS"):
            check_manifest(SCAO, ["science.fft_size=4096"], out_dir=small / "out")
    finally:
        subprocess.run(["umount", str(small)])


def test_tls_needs_its_files(tmp_path):
    with pytest.raises(ManifestError, match="bus.tls_ca: a PEM file"):
        check_manifest(SCAO, ["bus.tls=true"])
    (tmp_path / "ca.pem").write_text("x")
    (tmp_path / "local.pem").write_text("x")
    with pytest.raises(ManifestError, match=r"bus.tls_private_key: an existing PEM file for host 'local'"):
        check_manifest(
            SCAO,
            [
                "bus.tls=true",
                f"bus.tls_ca={tmp_path}/ca.pem",
                f"bus.tls_certificate={tmp_path}/{{host}}.pem",
                f"bus.tls_private_key={tmp_path}/k.key",
            ],
        )


# ------------------------------------------------------------------------------------- the fuzz
JUNK_VALUES = [
    -5,
    -1,
    0,
    1,
    2,
    3,
    1e-30,
    1e-9,
    1.65,
    16,
    1e30,
    10**20,
    100000,
    math.inf,
    -math.inf,
    math.nan,
    "abc",
    "",
    [],
    [1, 2],
    {},
    {"x": 1},
    True,
    False,
    0.5,
    1e6,
]
JUNK_TEXT = [
    "abc",
    "-5",
    "1e400",
    "[1,2",
    "{",
    "nan",
    "inf",
    "-inf",
    "0x10",
    "",
    "1e-30",
    "100000",
    "true",
    "[[]]",
    "{a=1}",
    '"x"',
    "1.65",
    "-0",
    "99999999999999999999999",
]


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))
    yield path


def _mutate(raw: dict, rng: random.Random) -> dict:
    raw = copy.deepcopy(raw)
    for _ in range(rng.randint(1, 3)):
        paths = [p for p in _leaves(raw) if p]
        path = rng.choice(paths)
        parent = raw
        for part in path[:-1]:
            parent = parent[part]
        what = rng.random()
        if what < 0.15 and isinstance(parent, dict):
            del parent[path[-1]]
        elif what < 0.25 and isinstance(parent, dict):
            parent[f"junk_{rng.randint(0, 9)}"] = rng.choice(JUNK_VALUES)
        else:
            parent[path[-1]] = rng.choice(JUNK_VALUES)
    return raw


def _write_toml(raw: dict, path) -> bool:
    """Write ``raw`` as TOML (our own small writer: nested tables as inline tables); False if a value
    cannot be written in TOML (None)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f'"{k}" = {value(x)}' for k, x in v.items()) + "}"
        raise TypeError(type(v))

    lines = []
    for k, v in raw.items():
        lines.append(f'"{k}" = {value(v)}')
    path.write_text("\n".join(lines) + "\n")
    return True


def _expect_refused_or_ok(path, overrides, case: str) -> None:
    try:
        check_manifest(path, overrides)
    except AosimError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg.strip() and "Traceback" not in msg, f"{case}: {msg!r}"
    # anything else propagates and fails the test: a traceback `aosim check` would have printed


def test_fuzzed_manifests_are_refused_in_one_line_or_accepted(tmp_path):
    rng = random.Random(20261217)
    raws = [tomllib.loads(p.read_text()) for p in MANIFESTS if "elt-42m" not in p.name]
    for i in range(150):
        raw = _mutate(rng.choice(raws), rng)
        path = tmp_path / f"m{i}.toml"
        _write_toml(raw, path)
        _expect_refused_or_ok(path, [], f"mutated manifest {i}: {path.read_text()[:2000]}")


def test_fuzzed_set_values_are_refused_in_one_line_or_accepted():
    rng = random.Random(17)
    for i in range(150):
        manifest = rng.choice([p for p in MANIFESTS if "elt-42m" not in p.name])
        raw = tomllib.loads(manifest.read_text())
        names = [s.get("name") for s in raw.get("services", [])]
        keys = []
        for path in _leaves(raw):
            if path and path[0] == "services" and len(path) >= 3 and isinstance(path[1], int):
                rest = [str(p) for p in path[2:]]
                keys.append(".".join([names[path[1]]] + (rest[1:] if rest[0] == "params" else rest)))
            elif path and path[0] != "services":
                keys.append(".".join(str(p) for p in path))
        keys += ["nosuch.x", "run", "run.nosuch", "bus.window", "hosts.local.address", "atmos.layers.7.height_m"]
        overrides = []
        for _ in range(rng.randint(1, 3)):
            key = rng.choice(keys)
            overrides.append(rng.choice([f"{key}={rng.choice(JUNK_TEXT)}", key, f"={rng.choice(JUNK_TEXT)}"]))
        _expect_refused_or_ok(manifest, overrides, f"{manifest.name} --set {overrides}")


def test_aosim_check_cli_never_prints_a_traceback(tmp_path):
    """The command itself, on a few of the fuzz's inputs (each a process)."""
    rng = random.Random(5)
    raw = tomllib.loads(SCAO.read_text())
    for i in range(6):
        path = tmp_path / f"c{i}.toml"
        _write_toml(_mutate(raw, rng), path)
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "aosim.cli",
                "check",
                str(path),
                "--set",
                rng.choice(["run.seed=-1", "atmos.r0_m=abc", "shared.pupil_pixels=1e9", "x=1"]),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=HANG_GUARD_S,
        )
        assert r.returncode in (0, 2) and "Traceback" not in r.stderr, r.stderr
        if r.returncode == 2:
            assert len(r.stderr.strip().splitlines()) == 1, r.stderr
