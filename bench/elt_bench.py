"""The paper's ELT systems on this machine: set-up, ms per iteration and per stage, peak memory.

Runs each manifest with ``aosim up --single-process`` for a few iterations, reads the run's
``summary.json`` (per-stage step times) and prints them beside the paper's table (Basden et al.,
"The Durham ELT adaptive optics simulation platform": 70 s per 5 ms iteration on five Cray XD1
nodes with FPGAs), with the time of one 8192² complex64 FFT measured in the same run as the floor
of the science step. Set-up is the run's wall time less its iterations; peak memory is the run
process's maximum resident set size.

    .venv/bin/python bench/elt_bench.py                       # both manifests (~10 min)
    .venv/bin/python bench/elt_bench.py --only elt-42m-scao --iterations 100
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: The paper's Table "time spent in each algorithm of the ELT simulation", seconds per iteration.
PAPER_S = {"science": 70.0, "pupil phase": 6.1, "dm": 2.8, "wfs": 0.6, "recon (SOR)": 2.0, "atmos (per layer)": 2.9}
CASES = {"elt-42m": 4, "elt-42m-scao": 60}


def fft_floor_s(n: int = 8192) -> float:
    """Seconds for one n² complex64 FFT (aosim.optics.fft.FFT2: deterministic row-column pyFFTW,
    1 thread; a plain 2-D FFTW_ESTIMATE plan is several times slower here), best of 2."""
    from aosim.optics.fft import FFT2

    plan = FFT2((n, n), "forward")
    plan.input_array[: n // 2, : n // 2] = 1.0
    best = np.inf
    for _ in range(2):
        t = time.perf_counter()
        plan()
        best = min(best, time.perf_counter() - t)
    return best


def science_memory_gb(n: int = 4096, N: int = 8192) -> tuple[float, float]:
    """(peak RSS GB of the science stage's arrays for one target of elt-42m, s per PSF): the
    PSFImager, the instantaneous PSF and the float64 long exposure, in a fresh process."""
    code = f"""
import time, numpy as np
from aosim.optics.pupil import make_pupil
from aosim.services.science.imaging import PSFImager
pupil = make_pupil({n}, 42.0, 0.0, 0, 0.0, 0.0)
im = PSFImager(pupil, 42.0 / {n}, 1.65e-6, fft_size={N})
psf = np.zeros(({N}, {N}), np.float32); le = np.zeros(({N}, {N}))
opd = np.zeros(({n}, {n}), np.float32)
t = time.perf_counter(); im.psf(opd, out=psf); le += psf; dt = time.perf_counter() - t
# VmHWM: this process's own peak (ru_maxrss would start from the parent's RSS at fork)
hwm_kb = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM"))
print(hwm_kb / 1e6, dt)
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    gb, dt = (float(v) for v in out.stdout.split())
    return gb, dt


def run_case(name: str, iterations: int, exposure_start: int = 1) -> dict:
    """One single-process run of compose/<name>.toml; returns its figures. ``setup_s`` is the
    process's wall time less its iterations: with exposure_start ≥ iterations (no long exposure, so
    no end-of-run metrics) that is the time to the first iteration, interpreter, imports and
    manifest validation included (plus writing the outputs)."""
    out = Path(tempfile.mkdtemp(prefix=f"{name}-"))
    rss_file = out / "max_rss_kb"
    # GNU time reports the run's own peak RSS (getrusage of this process's children would start
    # from this process's RSS at fork, and keeps the largest child's)
    cmd = [
        "/usr/bin/time",
        "-f",
        "%M",
        "-o",
        str(rss_file),
        sys.executable,
        "-m",
        "aosim.cli",
        "up",
        str(ROOT / "compose" / f"{name}.toml"),
        "--out",
        str(out),
        "--iterations",
        str(iterations),
        "--single-process",
        "--quiet",
        "--set",
        f"science.exposure_start={exposure_start}",
    ]
    if exposure_start >= iterations:
        cmd.append("--allow-implausible")  # no long exposure on purpose (aosim/compose/plausibility.py)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{name}: aosim up failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    peak_kb = int(rss_file.read_text().split()[-1])
    summary = json.loads((out / "summary.json").read_text())
    timing = summary["timing"]
    loop_s = timing["iteration_ms_mean"] * iterations / 1e3
    # the process's whole wall time (interpreter, imports, manifest validation included) less its loop
    return {
        "wall_s": wall,
        "setup_s": wall - loop_s,
        "iteration_ms": timing["iteration_ms_median"],
        "stages_ms": {k: v["step_ms_median"] for k, v in timing["stages"].items()},
        "peak_gb": peak_kb / 1e6,
        "science": summary.get("science", {}),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(CASES), help="one manifest only")
    ap.add_argument("--iterations", type=int, help="iterations per run (default: 4 for elt-42m, 60 for elt-42m-scao)")
    a = ap.parse_args()
    print(f"8192² complex64 FFT (FFT2, 1 thread): {fft_floor_s():.2f} s  — the floor of an elt-42m science step")
    gb, dt = science_memory_gb()
    print(f"elt-42m science arrays (4096² pupil, 8192² PSF, long exposure): peak RSS {gb:.2f} GB, {dt:.2f} s per PSF")
    print("paper (Cray XD1 + FPGAs, s per iteration): " + ", ".join(f"{k} {v:g}" for k, v in PAPER_S.items()))
    for name in [a.only] if a.only else list(CASES):
        setup_s = run_case(name, 1, exposure_start=10)["setup_s"]
        r = run_case(name, a.iterations or CASES[name])
        r["setup_s"] = setup_s
        stages = ", ".join(f"{k} {v:.0f}" for k, v in r["stages_ms"].items())
        print(
            f"{name}: set-up {r['setup_s']:.1f} s, {r['iteration_ms']:.0f} ms per iteration (median), "
            f"peak RSS {r['peak_gb']:.2f} GB; per stage (ms): {stages}"
        )
        for target, s in r["science"].items():
            print(f"    {target}: Strehl {s.get('strehl')}, residual {s.get('residual_rms_nm')} nm")


if __name__ == "__main__":
    main()
