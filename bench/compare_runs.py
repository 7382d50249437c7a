"""Are two runs' outputs bit-identical? summary.json and every FITS file of two output directories.

Run: .venv/bin/python bench/compare_runs.py OUT_A OUT_B   (exit status 0: identical)

summary.json is compared exactly, leaving out what differs between any two runs (wall and step
times, the run id, the device process's description); FITS files HDU by HDU: dtype, shape and the
data bytes exactly, and the headers without dates. Used to check that a refactoring changes no result.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from astropy.io import fits

VOLATILE = {"wall_s", "run_id", "timing", "step_ms_median", "step_ms_mean", "device"}


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _header(hdu) -> dict:
    return {k: v for k, v in hdu.header.items() if k not in ("DATE", "DATE-OBS")}


def compare(a: Path, b: Path) -> bool:
    same = _strip(json.loads((a / "summary.json").read_text())) == _strip(json.loads((b / "summary.json").read_text()))
    print(f"summary.json (without {', '.join(sorted(VOLATILE))}): {'IDENTICAL' if same else 'DIFFERENT'}")
    names = sorted(p.name for p in a.glob("*.fits"))
    if names != sorted(p.name for p in b.glob("*.fits")):
        print("different FITS files")
        return False
    for name in names:
        with fits.open(a / name) as fa, fits.open(b / name) as fb:
            if len(fa) != len(fb):
                print(f"{name}: {len(fa)} against {len(fb)} HDUs")
                same = False
                continue
            for i, (ha, hb) in enumerate(zip(fa, fb)):
                data = (ha.data is None and hb.data is None) or (
                    ha.data is not None
                    and hb.data is not None
                    and ha.data.dtype == hb.data.dtype
                    and ha.data.shape == hb.data.shape
                    and ha.data.tobytes() == hb.data.tobytes()
                )
                header = _header(ha) == _header(hb)
                shape = None if ha.data is None else np.shape(ha.data)
                print(
                    f"{name}[{i}] data {'IDENTICAL' if data else 'DIFFERENT'} {shape}, "
                    f"header {'same' if header else 'DIFFERENT'}"
                )
                same &= data and header
    return same


if __name__ == "__main__":
    sys.exit(0 if compare(Path(sys.argv[1]), Path(sys.argv[2])) else 1)
