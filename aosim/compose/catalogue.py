"""The manifests shipped with aosim, found by name (``aosim up scao-8m``) from any directory.

The top-level folder ``compose/`` of the repository is installed as the package ``aosim.manifests``;
its ``*.toml`` files are package data, so a wheel carries them and an editable install reads them
from the checkout.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from aosim.errors import ManifestError

PACKAGE = "aosim.manifests"


def shipped_manifests() -> dict[str, Path]:
    """Return every shipped manifest by name.

    Returns
    -------
    dict of str to Path
        ``{name (file stem): path}`` of every shipped manifest, sorted by name.
    """
    folder = resources.files(PACKAGE)
    found = {Path(str(entry)).stem: Path(str(entry)) for entry in folder.iterdir() if entry.name.endswith(".toml")}
    return dict(sorted(found.items()))


def summary_line(path: Path) -> str:
    """Return the first line of the manifest's leading comment.

    Parameters
    ----------
    path : Path
        The manifest file.

    Returns
    -------
    str
        What it simulates, in one line ("" when the file does not start with a comment).
    """
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
        if line.strip():
            break
    return ""


def resolve_manifest(name_or_path: str | Path) -> Path:
    """Return a manifest file: the path itself when it exists, else the shipped manifest of that name.

    Parameters
    ----------
    name_or_path : str or Path
        A manifest file, or a shipped manifest's name (``scao-8m`` or ``scao-8m.toml``).

    Returns
    -------
    Path
        The manifest file.

    Raises
    ------
    ManifestError
        Naming the argument and the shipped names, when it is neither.
    """
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = shipped_manifests()
    name = path.stem if path.suffix == ".toml" and len(path.parts) == 1 else str(path)
    if name in shipped:
        return shipped[name]
    raise ManifestError(
        str(path),
        "-",
        "an existing manifest file or the name of a shipped manifest ("
        + ", ".join(shipped)
        + "; `aosim list` describes them)",
    )
