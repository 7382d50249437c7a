"""Packaging: the package list is complete, the shipped manifests are found by name, a user's own
``services/`` folder cannot shadow the shipped stages, and a built wheel runs a shipped manifest by
name from an empty directory.

The wheel test builds the wheel from a copy of the working tree (no build isolation: the test extra
brings setuptools and wheel), installs it without dependencies into a fresh virtual environment whose
only other path is this environment's site-packages as a plain path (a ``.pth`` line: the editable
install's finder there is not activated), and runs ``aosim up scao-8m`` there.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

from aosim.compose.catalogue import resolve_manifest, shipped_manifests
from aosim.errors import ManifestError

ROOT = Path(__file__).resolve().parent.parent


def package_folders() -> set[str]:
    """Dotted names of every package folder, as installed (services/ is aosim.services, compose/ is
    aosim.manifests)."""
    found = set()
    for top, installed in (("aosim", "aosim"), ("services", "aosim.services"), ("compose", "aosim.manifests")):
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top).parts
            found.add(".".join((installed, *rel)))
    return found


def test_pyproject_lists_every_package():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert set(tool["packages"]) == package_folders()
    assert tool["package-dir"] == {"aosim": "aosim", "aosim.services": "services", "aosim.manifests": "compose"}


def test_shipped_manifests_by_name():
    shipped = shipped_manifests()
    assert {"seeing-8m", "scao-8m", "elt-42m"} <= set(shipped)
    assert resolve_manifest("scao-8m") == shipped["scao-8m"]
    assert resolve_manifest("scao-8m.toml") == shipped["scao-8m"]
    with pytest.raises(ManifestError, match="scao-8m.*aosim list"):
        resolve_manifest("no-such-manifest")


def _run(cmd, cwd, env=None):
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env)


def _shadowing_services(folder: Path) -> None:
    """A user's folder named services/ whose packages break on import, as a trap."""
    for name in ("", "atmos", "wfs"):
        pkg = folder / "services" / name
        pkg.mkdir(parents=True, exist_ok=True)
        (pkg / "__init__.py").write_text("raise ImportError('the user folder was imported')\n")


def test_a_users_services_folder_does_not_shadow_the_stages(tmp_path):
    _shadowing_services(tmp_path)
    out = _run([sys.executable, "-m", "aosim.cli", "check", "scao-8m"], tmp_path)
    assert out.returncode == 0, out.stderr
    assert "manifest OK" in out.stdout


def test_built_wheel_runs_a_shipped_manifest_by_name(tmp_path):
    src = tmp_path / "src"
    files = _run(["git", "ls-files", "-co", "--exclude-standard"], ROOT).stdout.split("\n")
    for rel in filter(None, files):
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            (src / rel).write_bytes((ROOT / rel).read_bytes())
    built = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path / "dist"),
            str(src),
        ],
        tmp_path,
    )
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "dist").glob("aosim-*.whl")

    venv = tmp_path / "venv"
    assert _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path).returncode == 0
    python = venv / "bin" / "python"
    venv_site = Path(
        _run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path).stdout.strip()
    )
    (venv_site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    installed = _run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)], tmp_path
    )
    assert installed.returncode == 0, installed.stderr

    work = tmp_path / "work"
    _shadowing_services(work)
    env = {**os.environ, "AOSIM_RUNTIME_DIR": str(tmp_path / "registry")}
    where = _run(
        [str(python), "-c", "import aosim, aosim.services.atmos as a; print(aosim.__file__); print(a.__file__)"],
        work,
        env,
    )
    assert where.returncode == 0, where.stderr
    assert all(line.startswith(str(venv)) for line in where.stdout.split()), where.stdout
    listed = _run([str(venv / "bin" / "aosim"), "list"], work, env)
    assert listed.returncode == 0 and "scao-8m" in listed.stdout, listed.stderr
    ran = _run(
        [
            str(venv / "bin" / "aosim"),
            "up",
            "scao-8m",
            "--single-process",
            "--iterations",
            "3",
            "--quiet",
            "--set",
            "science.exposure_start=0",
            "--out",
            str(work / "out"),
        ],
        work,
        env,
    )
    assert ran.returncode == 0, ran.stdout + ran.stderr
    assert (work / "out" / "summary.json").is_file()
