"""The import contract, checked on the source (every file's AST, no import executed):

* a service package (``services/X``) never imports another (``services/Y``): what two services share
  lives in ``aosim`` (``aosim.optics`` physics, ``aosim.ports`` contracts, ``aosim.Stage``);
* ``aosim`` never imports ``services``: the runtime loads stages by the name a manifest gives
  (``importlib``), not by import statements;
* the runtime's layers import only the layers before them in ``LAYERS`` (compose → transport →
  control → runtime → viewer → study), and only ``aosim.transport`` imports ``zenoh``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def package_of(path: Path) -> str:
    """Dotted package a file's relative imports start from."""
    module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def imported_modules(source: str, package: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import statement in ``source``, a file of ``package``
    (relative imports resolved against it)."""
    tree = ast.parse(source)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            # "from services import wfs" imports the package services.wfs
            if name in ("services", "aosim", "aosim.services"):
                found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return found


def service_of(module: str) -> str | None:
    """The service a module belongs to: ``aosim.services.X...`` (as installed) or ``services.X...``
    (the folder's own name, as a relative import resolves)."""
    parts = module.split(".")
    if parts[:2] == ["aosim", "services"]:
        parts = parts[1:]
    return parts[1] if parts[0] == "services" and len(parts) > 1 else None


def is_services(module: str) -> bool:
    return module.split(".")[0] == "services" or module.split(".")[:2] == ["aosim", "services"]


def python_files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def test_the_checker_sees_every_kind_of_import():
    """The checker itself: absolute, from-, relative and package imports are all found."""
    source = (
        "import services.wfs.stage\nfrom services.recon import stage\nfrom ..science import x\n"
        "from services import atmos\nfrom . import mirrors\ndef f():\n    import services.dm.stage\n"
        "import aosim.services.fpga_bridge.client\n"
    )
    names = {m for _, m in imported_modules(source, "services.dm")}
    assert {
        "services.wfs.stage",
        "services.recon",
        "services.science",
        "services.atmos",
        "services.dm",
        "services.dm.stage",
    } <= names
    assert [service_of(m) for m in sorted(names)] == [
        "fpga_bridge",
        None,
        "atmos",
        "dm",
        "dm",
        "recon",
        "science",
        "wfs",
    ]


@pytest.mark.parametrize("path", python_files("services"), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_service_imports_another(path):
    own = path.relative_to(ROOT).parts[1] if len(path.relative_to(ROOT).parts) > 2 else None
    bad = [
        (line, m)
        for line, m in imported_modules(path.read_text(), package_of(path))
        if service_of(m) not in (None, own)
    ]
    assert not bad, (
        f"{path.relative_to(ROOT)} imports another service: "
        + ", ".join(f"{m} (line {line})" for line, m in bad)
        + "; move what they share to aosim (optics, ports)"
    )


@pytest.mark.parametrize("path", python_files("aosim"), ids=lambda p: str(p.relative_to(ROOT)))
def test_aosim_never_imports_services(path):
    bad = [(line, m) for line, m in imported_modules(path.read_text(), package_of(path)) if is_services(m)]
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}: aosim loads stages by name, never imports them"


# Each layer may import itself and the layers listed before it, never one after it.
LAYERS = ["compose", "transport", "control", "runtime", "viewer", "study"]
ZENOH_ALLOWED = ("aosim.transport",)


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "aosim" and len(parts) > 1 and parts[1] in LAYERS else None


def test_the_layer_checker_knows_the_layers():
    assert [layer_of(m) for m in ("aosim.compose.manifest", "aosim.transport", "aosim.optics.fft", "numpy")] == [
        "compose",
        "transport",
        None,
        None,
    ]


@pytest.mark.parametrize(
    "path", [p for layer in LAYERS for p in python_files(f"aosim/{layer}")], ids=lambda p: str(p.relative_to(ROOT))
)
def test_layers_import_only_the_layers_before_them(path):
    own = path.relative_to(ROOT).parts[1]
    allowed = set(LAYERS[: LAYERS.index(own) + 1])
    imports = imported_modules(path.read_text(), package_of(path))
    bad = [(line, m) for line, m in imports if layer_of(m) not in (None, *allowed)]
    assert not bad, (
        f"{path.relative_to(ROOT)} (layer {own}) imports a later layer: "
        + ", ".join(f"{m} (line {line})" for line, m in bad)
        + f"; allowed: {sorted(allowed)}"
    )
    if not package_of(path).startswith(ZENOH_ALLOWED):
        zenoh = [(line, m) for line, m in imports if m == "zenoh" or m.startswith("zenoh.")]
        assert not zenoh, f"{path.relative_to(ROOT)} imports zenoh (line {zenoh[0][0]}): only aosim.transport may"


@pytest.mark.parametrize(
    "path",
    python_files("aosim") + python_files("services") + python_files("tests") + python_files("bench"),
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_stages_are_imported_by_their_installed_name(path):
    """``services/`` is installed as ``aosim.services``: importing it as ``services`` would load a second
    copy of every module (or a user's own folder of that name)."""
    if path.parent == ROOT / "tests" and path.name == "test_import_contract.py":
        return  # its checker test parses such imports in a string
    tree = ast.parse(path.read_text())
    bad = [
        node.lineno
        for node in ast.walk(tree)
        if (isinstance(node, ast.Import) and any(a.name.split(".")[0] == "services" for a in node.names))
        or (isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").split(".")[0] == "services")
    ]
    assert not bad, f"{path.relative_to(ROOT)} line {bad[0]}: import aosim.services..., not services..."
