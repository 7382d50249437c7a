"""Files that an interrupted run never leaves torn: written beside their target, then renamed."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename.

    The file gets the permissions a plain ``open(path, "w")`` would give (0666 less the umask), not
    the 0600 of :func:`tempfile.mkstemp`.

    Parameters
    ----------
    path : Path or str
        The target file; its folder is created if missing.
    text : str
        The whole content of the file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` as indented JSON to ``path`` as :func:`write_text_atomic` writes text.

    Parameters
    ----------
    path : Path or str
        The target file; its folder is created if missing.
    data : dict
        A JSON-serialisable mapping, written with an indent of 2 and a final newline.
    """
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False) + "\n")
