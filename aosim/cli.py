"""Command line: `aosim check MANIFEST`, `aosim up MANIFEST --out DIR ...`."""

from __future__ import annotations

import argparse
import json
import os
import sys

from aosim.errors import AosimError


def _cmd_check(args) -> int:
    from aosim.compose.graph import describe
    from aosim.compose.manifest import load_manifest
    manifest = load_manifest(args.manifest, args.set)
    print(describe(manifest))
    print("\nmanifest OK")
    return 0


def _cmd_up(args) -> int:
    from aosim.runtime.launcher import launch
    if args.enable_exec:
        if len(os.environ.get("AOSIM_EXEC_SECRET", "")) < 16:
            print("aosim: error: --enable-exec needs AOSIM_EXEC_SECRET (>= 16 characters)", file=sys.stderr)
            return 2
        os.environ["AOSIM_ENABLE_EXEC"] = "1"
    else:
        os.environ.pop("AOSIM_ENABLE_EXEC", None)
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
        def fig(key, spec):  # figures a manifest did not ask for (science.shape_metrics = false) are None
            return "—" if sci.get(key) is None else format(sci[key], spec)

        print(f"  {name:<10} λ={sci['wavelength_m'] * 1e6:.3f} µm at {sci['position_arcsec']}\"  "
              f"Strehl {sci['strehl']:.4f} (phase {fig('strehl_phase', '.4f')})  FWHM {fig('fwhm_arcsec', '.4f')}\"  "
              f"EE50 {fig('ee50_arcsec', '.4f')}\"  EE80 {fig('ee80_arcsec', '.4f')}\"  "
              f"residual {fig('residual_rms_nm', '.0f')} nm")
    print(f"outputs in {result.out_dir}/ (summary.json, FITS)")
    if args.json:
        print(json.dumps(s, indent=2))
    return {"completed": 0, "stopped": 130, "failed": 1}[result.status]


def _cmd_ps(args) -> int:
    from aosim.control.client import Simulation
    from aosim.control.registry import runs
    rows = [("RUN", "SERVICE", "ALIVE", "ITERATION", "RATE_HZ", "HELD")]
    for info in runs():
        try:
            with Simulation(info["run_id"], info["endpoints"], timeout_s=args.timeout) as sim:
                services = sim.services
        except Exception as exc:  # a run that does not answer is shown, not hidden
            rows.append((info["run_id"], "-", f"no reply ({exc})"[:40], "-", "-", "-"))
            continue
        rows.append((info["run_id"], f"({info['name']})", "yes", "", "", ""))
        for name, st in services.items():
            rows.append(("", name, "yes", str(st["loop_iteration"]), f"{st['rate_hz']:.1f}", "yes" if st["held"] else "no"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    return 0


def _cmd_ctl(args) -> int:
    from aosim.control.client import connect
    from aosim.compose.manifest import parse_value
    with connect(args.run, endpoints=args.endpoint or None) as sim:
        verb, rest = args.verb, args.args
        if verb == "status":
            result = sim.status()
        elif verb == "pause":
            result = {"held_at": sim.pause()}
        elif verb == "resume":
            sim.resume()
            result = "resumed"
        elif verb == "step":
            result = {"hold_at": sim.step(int(rest[0]) if rest else 1)}
        elif verb == "stop":
            sim.stop()
            result = "stopping"
        elif verb in ("get", "set", "snapshot", "exec", "params"):
            if not rest and verb != "params":
                raise SystemExit(f"aosim ctl {verb} needs an argument")
            if verb == "exec":
                service, code = (rest[0], " ".join(rest[1:])) if len(rest) > 1 else (rest[0].split(".")[0], "")
                result = sim[service].exec(code)
            elif verb == "params":
                result = sim.request(rest[0], "params")
            else:
                service, _, path = rest[0].partition(".")
                if verb == "get":
                    result = sim[service].get(path)
                elif verb == "set":
                    result = sim[service].set(path, parse_value(" ".join(rest[1:])))
                else:
                    snap = sim[service].snapshot(path)
                    arr = snap["array"]
                    result = {"iteration": snap["iteration"], "shape": list(arr.shape), "dtype": str(arr.dtype),
                              "min": float(arr.min()), "max": float(arr.max()), "units": snap["units"]}
                    if args.save:
                        import numpy as np
                        np.save(args.save, arr)
                        result["saved"] = args.save
        else:
            raise SystemExit(f"unknown verb {verb}")
    print(json.dumps(result, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else repr(o)))
    return 0


def _cmd_view(args) -> int:
    from aosim.viewer.rerun_bridge import lower_priority, run_viewer
    mode = "save" if args.save else "connect" if args.connect else "serve-web" if args.serve_web else "spawn"
    got = lower_priority(args.priority)   # this whole process is the viewer: it yields the CPU to the run
    if got != args.priority:              # not fatal: the viewer works, only at a higher priority than asked
        print(f"aosim view: could not set priority {args.priority!r}; running at {got!r}", file=sys.stderr)
    return run_viewer(args.run, mode, target=args.save or args.connect, duration_s=args.duration,
                      endpoints=args.endpoint or None, image_hz=args.image_hz, all_outputs=args.all_outputs)


def _cmd_list(args) -> int:
    from aosim.compose.catalogue import shipped_manifests, summary_line
    shipped = shipped_manifests()
    width = max(map(len, shipped), default=0)
    for name, path in shipped.items():
        print(f"{name:<{width}}  {summary_line(path)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    import aosim
    p = argparse.ArgumentParser(prog="aosim", description="End-to-end adaptive optics simulation on a Zenoh bus.")
    p.add_argument("--version", action="version", version=f"aosim {aosim.__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    ls = sub.add_parser("list", help="the shipped manifests, one line each (run one by name: aosim up NAME)")
    ls.set_defaults(func=_cmd_list)
    c = sub.add_parser("check", help="validate a manifest; print the graph and the placement")
    c.add_argument("manifest", help="a manifest file or the name of a shipped one (aosim list)")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value by dotted path")
    c.set_defaults(func=_cmd_check)
    u = sub.add_parser("up", help="launch every process of this host and run the simulation")
    u.add_argument("manifest", help="a manifest file or the name of a shipped one (aosim list)")
    u.add_argument("--out", required=True, help="output directory (summary.json, FITS)")
    u.add_argument("--iterations", type=int, default=None)
    u.add_argument("--single-process", action="store_true", help="all stages in this one process (same results)")
    u.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value by dotted path")
    u.add_argument("--host", default=None, help="which manifest host this is (when services span several)")
    u.add_argument("--run-id", default=None, help="bus name of the run (default: run.name)")
    u.add_argument("--quiet", action="store_true", help="no progress line")
    u.add_argument("--json", action="store_true", help="print summary.json too")
    u.add_argument("--enable-exec", action="store_true",
                   help="allow authenticated `exec` requests (needs AOSIM_EXEC_SECRET, >= 16 characters)")
    u.set_defaults(func=_cmd_up)
    ps = sub.add_parser("ps", help="running simulations on this host and their services")
    ps.add_argument("--timeout", type=float, default=3.0)
    ps.set_defaults(func=_cmd_ps)
    ctl = sub.add_parser("ctl", help="control a running simulation")
    ctl.add_argument("run", help="run name or id")
    ctl.add_argument("verb", choices=["status", "pause", "resume", "step", "get", "set", "snapshot", "exec", "params",
                                      "stop"])
    ctl.add_argument("args", nargs="*", help="step N | get SVC.PATH | set SVC.PATH VALUE | snapshot SVC.PORT | "
                                             "exec SVC CODE | params SVC")
    ctl.add_argument("--endpoint", action="append", default=[], help="bus endpoint of a run on another host")
    ctl.add_argument("--save", default=None, help="snapshot: save the array to this .npy file")
    ctl.set_defaults(func=_cmd_ctl)
    v = sub.add_parser("view", help="live Rerun viewer of a running simulation (late join)",
                       epilog="kill -USR1 PID pauses a viewer (it leaves the bus, the run stops sending to it, "
                              "its recording stays open); kill -USR2 PID resumes it")
    v.add_argument("run")
    g = v.add_mutually_exclusive_group()
    g.add_argument("--spawn", action="store_true", help="start the native Rerun viewer (default)")
    g.add_argument("--connect", default=None, metavar="URL", help="send to a running Rerun viewer (gRPC URL)")
    g.add_argument("--serve-web", action="store_true", help="serve the web viewer on loopback")
    g.add_argument("--save", default=None, metavar="FILE.rrd", help="record to an .rrd file")
    v.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    v.add_argument("--endpoint", action="append", default=[], help="bus endpoint of a run on another host")
    v.add_argument("--image-hz", type=float, default=10.0, help="at most this many images per entity per second")
    v.add_argument("--all-outputs", action="store_true",
                   help="also follow the small vectors sent every iteration (DM state, commands): the run "
                        "then sends them to this viewer too")
    v.add_argument("--priority", choices=["idle", "low", "normal"], default="idle",
                   help="CPU scheduling of the viewer: idle (SCHED_IDLE: only CPU time the run leaves free; "
                        "default), low (niceness +10) or normal")
    v.set_defaults(func=_cmd_view)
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
