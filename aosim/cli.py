"""Command line: `aosim check MANIFEST`, `aosim up MANIFEST --out DIR ...`."""

from __future__ import annotations

import argparse
import json
import os
import sys

from aosim.errors import AosimError


def _cmd_check(args) -> int:
    from aosim.runtime.graph import describe
    from aosim.runtime.manifest import load_manifest
    manifest = load_manifest(args.manifest, args.set)
    print(describe(manifest))
    print("\nmanifest OK")
    return 0


def _cmd_up(args) -> int:
    from aosim.runtime.launcher import launch
    result = launch(args.manifest, args.out, overrides=args.set, iterations=args.iterations,
                    single_process=args.single_process, host=args.host, run_id=args.run_id,
                    progress=not args.quiet)
    s = result.summary
    print(f"\nrun {s['run']['name']}: {s['run']['status']} after {s['run']['iterations_done']} iterations "
          f"({s['run']['placement']})")
    t = s["timing"]
    if t.get("iteration_ms_median") is not None:
        stages = ", ".join(f"{k} {v['step_ms_median']:.3f}" for k, v in t["stages"].items()
                           if v.get("step_ms_median") is not None)
        print(f"iteration {t['iteration_ms_median']:.3f} ms median; per stage (ms): {stages}")
    for name, sci in (s.get("science") or {}).items():
        if sci.get("strehl") is None:
            print(f"  {name:<10} no frame in the long exposure (exposure_start >= iterations)")
            continue
        print(f"  {name:<10} λ={sci['wavelength_m'] * 1e6:.3f} µm at {sci['position_arcsec']}\"  "
              f"Strehl {sci['strehl']:.4f} (phase {sci['strehl_phase']:.4f})  FWHM {sci['fwhm_arcsec']:.4f}\"  "
              f"EE50 {sci['ee50_arcsec']:.4f}\"  EE80 {sci['ee80_arcsec']:.4f}\"  residual {sci['residual_rms_nm']:.0f} nm")
    print(f"outputs in {result.out_dir}/ (summary.json, FITS)")
    if args.json:
        print(json.dumps(s, indent=2))
    return {"completed": 0, "stopped": 130, "failed": 1}[result.status]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aosim", description="End-to-end adaptive optics simulation on a Zenoh bus.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="validate a manifest; print the graph and the placement")
    c.add_argument("manifest")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value by dotted path")
    c.set_defaults(func=_cmd_check)
    u = sub.add_parser("up", help="launch every process of this host and run the simulation")
    u.add_argument("manifest")
    u.add_argument("--out", required=True, help="output directory (summary.json, FITS)")
    u.add_argument("--iterations", type=int, default=None)
    u.add_argument("--single-process", action="store_true", help="all stages in this one process (same results)")
    u.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value by dotted path")
    u.add_argument("--host", default=None, help="which manifest host this is (when services span several)")
    u.add_argument("--run-id", default=None, help="bus name of the run (default: run.name)")
    u.add_argument("--quiet", action="store_true", help="no progress line")
    u.add_argument("--json", action="store_true", help="print summary.json too")
    u.set_defaults(func=_cmd_up)
    return p


def main(argv: list[str] | None = None) -> int:
    # one BLAS thread per process: small GEMMs (WFS, reconstructor) are slower with more here, and
    # a fixed thread count keeps results bit-identical across placements; set before numpy loads
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except AosimError as exc:
        print(f"aosim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
