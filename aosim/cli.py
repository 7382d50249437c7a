"""Command line: `aosim check MANIFEST`, `aosim up MANIFEST --out DIR ...`, `aosim sweep`, `aosim plot`."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from aosim.errors import AosimError


def _cmd_check(args) -> int:
    from aosim.compose.graph import describe
    from aosim.compose.manifest import load_manifest

    try:
        manifest = check_manifest(args.manifest, args.set, args.allow_implausible)
        if args.expanded:
            from aosim.compose.expanded import expanded_toml

            print(expanded_toml(manifest, load_manifest(args.manifest) if args.set else None), end="")
            return 0
        text = describe(manifest)
    except AosimError:
        raise
    except Exception as exc:  # never a traceback from `aosim check` (tests/compose/test_plausibility.py fuzzes it)
        raise AosimError(
            f"{args.manifest}: could not be checked ({type(exc).__name__}: {exc}); "
            f"this is a bug in aosim, please report it"
        ) from None
    print(text)
    for name, why in manifest.removed.items():
        print(f"  left out: {name} ({why})")
    print("\nmanifest OK")
    return 0


def check_manifest(path, overrides, allow_implausible: bool = False, out_dir=None):
    """Load and validate a manifest and refuse what cannot run (aosim/compose/plausibility.py).

    Parameters
    ----------
    path : str or Path
        A manifest file or the name of a shipped manifest.
    overrides : list of str or None
        ``--set KEY=VALUE`` overrides, applied before validation.
    allow_implausible : bool, default False
        Let implausible (but runnable) values through.
    out_dir : str or Path, optional
        The output folder, whose free space is checked.

    Returns
    -------
    aosim.compose.manifest.Manifest
        The validated manifest.

    Raises
    ------
    ManifestError
        On the first problem, naming the file, the key and the expected value.
    """
    from aosim.compose.manifest import load_manifest
    from aosim.compose.plausibility import check_run

    manifest = load_manifest(path, overrides)
    check_run(manifest, allow_implausible, out_dir)
    return manifest


def _cmd_up(args) -> int:
    from aosim.runtime.launcher import launch

    if args.enable_exec:
        if len(os.environ.get("AOSIM_EXEC_SECRET", "")) < 16:
            print("aosim: error: --enable-exec needs AOSIM_EXEC_SECRET (>= 16 characters)", file=sys.stderr)
            return 2
        os.environ["AOSIM_ENABLE_EXEC"] = "1"
    else:
        os.environ.pop("AOSIM_ENABLE_EXEC", None)
    if args.resume is not None and args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        raise AosimError(f"--resume {args.resume} continues the run in that directory: --out {args.out} differs")
    out = args.out if args.resume is None else args.resume
    if out is None or (args.manifest is None and args.resume is None):
        raise AosimError("aosim up MANIFEST --out DIR (or aosim up [MANIFEST] --resume DIR)")
    result = launch(
        args.manifest,
        out,
        overrides=args.set,
        iterations=args.iterations,
        single_process=args.single_process,
        host=args.host,
        run_id=args.run_id,
        progress=not args.quiet,
        credential=args.credential,
        allow_implausible=args.allow_implausible,
        resume=args.resume is not None,
    )
    s = result.summary
    print(
        f"\nrun {s['run']['name']}: {s['run']['status']} after {s['run']['iterations_done']} iterations "
        f"({s['run']['placement']})"
    )
    t = s["timing"]
    if t.get("iteration_ms_median") is not None:
        stages = ", ".join(
            f"{k} {v['step_ms_median']:.3f}" for k, v in t["stages"].items() if v.get("step_ms_median") is not None
        )
        print(f"iteration {t['iteration_ms_median']:.3f} ms median; per stage (ms): {stages}")
    for name, sci in (s.get("science") or {}).items():
        if sci.get("strehl") is None:
            print(f"  {name:<10} no frame in the long exposure (exposure_start >= iterations)")
            continue

        def fig(key, spec):  # figures a manifest did not ask for (science.shape_metrics = false) are None
            return "—" if sci.get(key) is None else format(sci[key], spec)

        print(
            f'  {name:<10} λ={sci["wavelength_m"] * 1e6:.3f} µm at {sci["position_arcsec"]}"  '
            f'Strehl {sci["strehl"]:.4f} (phase {fig("strehl_phase", ".4f")})  FWHM {fig("fwhm_arcsec", ".4f")}"  '
            f'EE50 {fig("ee50_arcsec", ".4f")}"  EE80 {fig("ee80_arcsec", ".4f")}"  '
            f"residual {fig('residual_rms_nm', '.0f')} nm"
        )
    print(f"outputs in {result.out_dir}/ (summary.json, FITS)")
    if args.json:
        print(json.dumps(s, indent=2))
    return {"completed": 0, "stopped": 130, "failed": 1}[result.status]


def _cmd_sweep(args) -> int:
    from aosim.study.sweep import parse_over, sweep

    doc = sweep(
        args.manifest,
        parse_over(args.over, args.manifest),
        args.seeds,
        args.out,
        jobs=args.jobs,
        sets=args.set,
        iterations=args.iterations,
        scheduler=args.scheduler,
        progress=not args.quiet,
    )
    failed = [r for r in doc["runs"] if r["status"] not in ("completed", "not run", "stopped")]
    print(f"sweep: {doc['n_completed']}/{doc['n_runs']} runs completed; results in {args.out}/sweep.csv, sweep.json")
    for r in failed:
        print(f"  {r['status']}: {r['values']} seed {r['seed']} ({r['dir']}): {r['error']}", file=sys.stderr)
    if doc["stopped"]:
        print("sweep stopped: the same command continues it (finished runs are kept)", file=sys.stderr)
        return 130
    unfinished = [r for r in doc["runs"] if r["status"] != "completed"]
    return 1 if unfinished else 0


def _cmd_plot(args) -> int:
    from aosim.study.plots import plot

    for path in plot(args.dir, args.out):
        print(path)
    return 0


def _cmd_ps(args) -> int:
    from aosim.control.client import Simulation
    from aosim.control.registry import client_session_trust, runs

    rows = [("RUN", "SERVICE", "ALIVE", "ITERATION", "RATE_HZ", "HELD")]
    for info in runs():
        try:
            with Simulation(
                info["run_id"],
                info["endpoints"],
                timeout_s=args.timeout,
                trust=client_session_trust(info["run_id"], info),
            ) as sim:
                services = sim.services
        except Exception as exc:  # a run that does not answer is shown, not hidden
            rows.append((info["run_id"], "-", f"no reply ({exc})"[:40], "-", "-", "-"))
            continue
        rows.append((info["run_id"], f"({info['name']})", "yes", "", "", ""))
        for name, st in services.items():
            rows.append(
                ("", name, "yes", str(st["loop_iteration"]), f"{st['rate_hz']:.1f}", "yes" if st["held"] else "no")
            )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    return 0


def _certificates_for(args, path):
    """``aosim credential FILE --isolation MANIFEST``: a CA and every participant's certificate, beside FILE."""
    import shutil

    from aosim.control.registry import certificates_beside, make_certificates
    from aosim.transport.session_plan import listen_address, participant_hosts

    manifest = check_manifest(args.isolation, args.set, args.allow_implausible)
    if not manifest.bus.isolate_participants:
        raise AosimError(
            f"{args.isolation}: bus.isolate_participants is false: these certificates are for a run "
            f"that isolates its participants (add --set bus.isolate_participants=true)"
        )
    folder = certificates_beside(path)
    if folder == path:
        raise AosimError(f"{path}: a credential file's name that does not end in {folder.suffix} (e.g. cred.json)")
    if folder.exists():
        raise AosimError(f"{folder}: exists already; a run's certificates are never overwritten")
    members = participant_hosts(manifest)
    addresses = {name: listen_address(manifest, host) for name, host in members}
    try:
        make_certificates(folder, addresses)
    except BaseException:  # a half-made folder would block the next try
        shutil.rmtree(folder, ignore_errors=True)
        raise
    hosts: dict[str, list[str]] = {}
    for name, host in members:
        hosts.setdefault(host, []).append(name)
    return folder, hosts


def _cmd_credential(args) -> int:
    from pathlib import Path

    from aosim.transport.trust import Credential, save_credential

    path = Path(args.file)
    if path.exists():
        raise AosimError(f"{path}: exists already; a credential file is never overwritten")
    if not args.isolation and (args.set or args.allow_implausible):
        raise AosimError("aosim credential: --set and --allow-implausible go with --isolation MANIFEST")
    made = _certificates_for(args, path) if args.isolation else None
    save_credential(path, Credential.new())
    print(
        f"new run credential in {path} (owner-only); give it to `aosim up --credential` on every host "
        f"and to remote clients (AOSIM_CREDENTIAL)"
    )
    if made:
        folder, hosts = made
        print(
            f"the run's certificates in {folder}/ (owner-only): copy it beside {path.name} to every host; "
            f"a host needs ca.pem, aosim.client.pem/.key and its own participants' .pem/.key "
            f"({'; '.join(h + ': ' + ', '.join(names) for h, names in hosts.items())})"
        )
    return 0


def _step_count(rest: list[str]) -> int:
    """``step N``: N a whole number >= 1 (one line otherwise, before anything is sent)."""
    if not rest:
        return 1
    if len(rest) > 1:
        raise AosimError(f"aosim ctl step takes one count, got {' '.join(rest)!r}")
    try:
        n = int(rest[0])
    except ValueError:
        raise AosimError(f"aosim ctl step N: N a whole number of iterations >= 1, got {rest[0]!r}") from None
    if n < 1:
        raise AosimError(f"aosim ctl step N: N a whole number of iterations >= 1, got {n}")
    return n


def _split_target(sim, text: str) -> tuple[str, str]:
    """Split ``SERVICE.PATH`` into (service, path).

    A service name may itself hold dots (array members such as ``lgs.0``), so the longest live
    service name that prefixes the text wins.
    """
    for name in sorted(sim.services, key=len, reverse=True):
        if text == name or text.startswith(name + "."):
            return name, text[len(name) + 1 :]
    service, _, path = text.partition(".")
    return service, path


def _service_verb(sim, verb: str, rest: list[str], save: str | None):
    """Run get / set / snapshot / exec / params on one service; return the result to print."""
    from aosim.compose.manifest import parse_value

    if verb == "exec":
        service, code = (rest[0], " ".join(rest[1:])) if len(rest) > 1 else (_split_target(sim, rest[0])[0], "")
        return sim[service].exec(code)
    if verb == "params":
        if not rest:
            raise AosimError("aosim ctl params SERVICE")
        return sim.request(rest[0], "params")
    service, path = _split_target(sim, rest[0])
    if verb == "get":
        return sim[service].get(path)
    if verb == "set":
        return sim[service].set(path, parse_value(" ".join(rest[1:])))
    snap = sim[service].snapshot(path)
    arr = snap["array"]
    result = {
        "iteration": snap["iteration"],
        "shape": list(arr.shape),
        "dtype": str(arr.dtype),
        "min": float(arr.min()),
        "max": float(arr.max()),
        "units": snap["units"],
    }
    if save:
        import numpy as np

        np.save(save, arr)
        result["saved"] = save
    return result


def _cmd_ctl(args) -> int:
    from aosim.control.client import connect

    verb, rest = args.verb, args.args
    steps = _step_count(rest) if verb == "step" else None  # bad arguments fail before connecting
    if verb in ("get", "set", "snapshot", "exec", "params") and not rest and verb != "params":
        raise AosimError(f"aosim ctl {verb} needs an argument")
    if verb == "set" and len(rest) < 2:
        raise AosimError("aosim ctl set SERVICE.PATH VALUE")
    with connect(args.run, endpoints=args.endpoint or None, credential=args.credential) as sim:
        if verb == "status":
            result = sim.status()
            if not args.json:
                print(status_table(result))
                return 0
        elif verb == "pause":
            result = {"held_at": sim.pause()}
        elif verb == "resume":
            sim.resume()
            result = "resumed"
        elif verb == "step":
            result = {"hold_at": sim.step(steps)}
        elif verb == "stop":
            sim.stop()
            result = "stopping"
        elif verb in ("get", "set", "snapshot", "exec", "params"):
            result = _service_verb(sim, verb, rest, args.save)
        else:
            raise SystemExit(f"unknown verb {verb}")
    print(json.dumps(result, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else repr(o)))
    return 0


def _cmd_view(args) -> int:
    from aosim.viewer.rerun_bridge import lower_priority, run_viewer

    mode = "save" if args.save else "connect" if args.connect else "serve-web" if args.serve_web else "spawn"
    if args.web_port is not None and mode != "serve-web":
        raise SystemExit("aosim view: --web-port is the web viewer's port: it needs --serve-web")
    if args.grpc_port is not None and mode not in ("serve-web", "spawn"):
        raise SystemExit(
            "aosim view: --grpc-port is the port of the Rerun server this viewer starts: it needs "
            "--serve-web or --spawn (with --connect the URL names the port)"
        )
    got = lower_priority(args.priority)  # this whole process is the viewer: it yields the CPU to the run
    if got != args.priority:  # not fatal: the viewer works, only at a higher priority than asked
        print(f"aosim view: could not set priority {args.priority!r}; running at {got!r}", file=sys.stderr)
    return run_viewer(
        args.run,
        mode,
        target=args.save or args.connect,
        duration_s=args.duration,
        endpoints=args.endpoint or None,
        image_hz=args.image_hz,
        all_outputs=args.all_outputs,
        grpc_port=args.grpc_port,
        web_port=args.web_port,
    )


def _port(text: str) -> int:
    """Parse a TCP port number from the command line (1-65535)."""
    try:
        port = int(text)
    except ValueError:
        port = 0
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port 1-65535, got {text!r}")
    return port


def _cmd_params(args) -> int:
    from aosim.compose.param_docs import stage_params

    listing = stage_params(args.impl)
    if args.json:
        print(json.dumps([p.to_dict() for p in listing], indent=2, default=repr))
    else:
        print(listing)
    return 0


def status_table(status: list[dict]) -> str:
    """Format ``aosim ctl RUN status`` as a table: one row per process of the run.

    Parameters
    ----------
    status : list of dict
        One status mapping per process (``process``, ``services``, ``iteration``,
        ``loop_iteration``, ``iterations``, ``rate_hz`` in hertz, ``held``, ``hold_at``).

    Returns
    -------
    str
        The table, a header line then one line per process, columns padded to align.
    """
    rows = [("PROCESS", "SERVICES", "PHASE", "ITERATION", "RATE_HZ", "HELD", "HOLD_AT")]
    for st in status:
        total, it, loop = st.get("iterations", 0), st.get("iteration", 0), st.get("loop_iteration", 0)
        calibration = total and it - loop
        if loop < 0:
            phase, at = "calibration", f"{it}/{calibration}"
        else:
            phase, at = ("done" if it >= total else "loop"), f"{loop}/{total - calibration}"
        rows.append(
            (
                str(st.get("process", "?")),
                "+".join(st.get("services") or []),
                phase,
                at,
                f"{st.get('rate_hz', 0.0):.1f}",
                "yes" if st.get("held") else "no",
                "-" if st.get("hold_at") is None else str(st["hold_at"]),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def _cmd_list(args) -> int:
    from aosim.compose.catalogue import shipped_manifests, summary_line

    shipped = shipped_manifests()
    width = max(map(len, shipped), default=0)
    for name, path in shipped.items():
        print(f"{name:<{width}}  {summary_line(path)}")
    return 0


IMPLAUSIBLE_HELP = (
    "run values outside the physically plausible ranges (wavelengths 0.1-30 µm, r0 1 cm-1 m at "
    "500 nm, telescope 5 cm-100 m, phase pixels larger than r0, exposure_start >= iterations)"
)


def build_parser() -> argparse.ArgumentParser:
    """Build the ``aosim`` argument parser, one sub-command each with its handler as ``func``.

    Returns
    -------
    argparse.ArgumentParser
        The parser of the whole command line.
    """
    import aosim

    p = argparse.ArgumentParser(prog="aosim", description="End-to-end adaptive optics simulation on a Zenoh bus.")
    p.add_argument("--version", action="version", version=f"aosim {aosim.__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    ls = sub.add_parser("list", help="the shipped manifests, one line each (run one by name: aosim up NAME)")
    ls.set_defaults(func=_cmd_list)
    pa = sub.add_parser("params", help="a stage's parameters: units, defaults, ranges, docs (offline)")
    pa.add_argument("impl", help='an implementation "module:Class", e.g. services.wfs:ShackHartmannWFS')
    pa.add_argument("--json", action="store_true", help="JSON instead of a table")
    pa.set_defaults(func=_cmd_params)
    c = sub.add_parser("check", help="validate a manifest; print the graph and the placement")
    c.add_argument("manifest", help="a manifest file or the name of a shipped one (aosim list)")
    c.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value by dotted path")
    c.add_argument("--allow-implausible", action="store_true", help=IMPLAUSIBLE_HELP)
    c.add_argument(
        "--expanded",
        action="store_true",
        help="print the expanded manifest (array members, every effective value, what --set changed)",
    )
    c.set_defaults(func=_cmd_check)
    u = sub.add_parser("up", help="launch every process of this host and run the simulation")
    u.add_argument(
        "manifest",
        nargs="?",
        default=None,
        help="a manifest file or the name of a shipped one (aosim list); with --resume: optional",
    )
    u.add_argument("--out", default=None, help="output directory (summary.json, FITS)")
    u.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the run in DIR from its newest complete checkpoint (run.checkpoint_every)",
    )
    u.add_argument("--iterations", type=int, default=None)
    u.add_argument("--single-process", action="store_true", help="all stages in this one process (same results)")
    u.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a value by dotted path")
    u.add_argument("--host", default=None, help="which manifest host this is (when services span several)")
    u.add_argument("--run-id", default=None, help="bus name of the run (default: run.name)")
    u.add_argument("--quiet", action="store_true", help="no progress line")
    u.add_argument("--json", action="store_true", help="print summary.json too")
    u.add_argument("--allow-implausible", action="store_true", help=IMPLAUSIBLE_HELP)
    u.add_argument(
        "--credential",
        default=None,
        metavar="FILE",
        help="the run's bus credential (made with `aosim credential FILE`; default: a new one, kept "
        "in the run registry; needed when services span hosts)",
    )
    u.add_argument(
        "--enable-exec",
        action="store_true",
        help="allow authenticated `exec` requests (needs AOSIM_EXEC_SECRET, >= 16 characters)",
    )
    u.set_defaults(func=_cmd_up)
    sw = sub.add_parser("sweep", help="run a manifest over parameter values and seeds (resumable)")
    sw.add_argument("manifest")
    sw.add_argument(
        "--over",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a swept key and its values (TOML); several --over: every combination",
    )
    sw.add_argument("--seeds", type=int, default=1, help="runs per point, seeds run.seed + 0 … N-1")
    sw.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs in parallel on this machine (with --scheduler: how many the cluster runs at once, for the ETA)",
    )
    sw.add_argument("--out", required=True, help="sweep directory (runs/, sweep.csv, sweep.json)")
    sw.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every run")
    sw.add_argument("--iterations", type=int, default=None)
    sw.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run on a Dask distributed cluster (tcp://host:8786; needs aosim[dask])",
    )
    sw.add_argument("--quiet", action="store_true", help="no progress line")
    sw.set_defaults(func=_cmd_sweep)
    pl = sub.add_parser("plot", help="figures (PNG) of a run directory or a sweep directory")
    pl.add_argument("dir", help="a run's --out (summary.json) or a sweep's --out (sweep.json)")
    pl.add_argument("--out", default=None, help="where the PNGs go (default: DIR)")
    pl.set_defaults(func=_cmd_plot)
    ps = sub.add_parser("ps", help="running simulations on this host and their services")
    ps.add_argument("--timeout", type=float, default=3.0)
    ps.set_defaults(func=_cmd_ps)
    ctl = sub.add_parser("ctl", help="control a running simulation")
    ctl.add_argument("run", help="run name or id")
    ctl.add_argument(
        "verb", choices=["status", "pause", "resume", "step", "get", "set", "snapshot", "exec", "params", "stop"]
    )
    ctl.add_argument(
        "args",
        nargs="*",
        help="step N | get SVC.PATH | set SVC.PATH VALUE | snapshot SVC.PORT | exec SVC CODE | params SVC",
    )
    ctl.add_argument("--endpoint", action="append", default=[], help="bus endpoint of a run on another host")
    ctl.add_argument("--save", default=None, help="snapshot: save the array to this .npy file")
    ctl.add_argument(
        "--credential",
        default=None,
        metavar="FILE",
        help="the run's credential file (default $AOSIM_CREDENTIAL, else the run's registry entry)",
    )
    ctl.add_argument("--json", action="store_true", help="status: JSON instead of a table (other verbs print JSON)")
    ctl.set_defaults(func=_cmd_ctl)
    cr = sub.add_parser("credential", help="make a new run credential file (owner-only) for `aosim up --credential`")
    cr.add_argument("file")
    cr.add_argument(
        "--isolation",
        metavar="MANIFEST",
        default=None,
        help="also make the certificates of a run of MANIFEST with bus.isolate_participants across hosts "
        "(a CA and one per participant, in FILE's name + .pki/)",
    )
    cr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="with --isolation: as for aosim up")
    cr.add_argument("--allow-implausible", action="store_true", help="with --isolation: as for aosim check")
    cr.set_defaults(func=_cmd_credential)
    v = sub.add_parser(
        "view",
        help="live Rerun viewer of a running simulation (late join)",
        epilog="kill -USR1 PID pauses a viewer (it leaves the bus, the run stops sending to it, "
        "its recording stays open); kill -USR2 PID resumes it",
    )
    v.add_argument("run")
    g = v.add_mutually_exclusive_group()
    g.add_argument("--spawn", action="store_true", help="start the native Rerun viewer (default)")
    g.add_argument("--connect", default=None, metavar="URL", help="send to a running Rerun viewer (gRPC URL)")
    g.add_argument("--serve-web", action="store_true", help="serve the web viewer on loopback")
    g.add_argument("--save", default=None, metavar="FILE.rrd", help="record to an .rrd file")
    v.add_argument(
        "--grpc-port",
        type=_port,
        default=None,
        metavar="PORT",
        help="port of the Rerun gRPC server (--serve-web, --spawn); default: a free one",
    )
    v.add_argument(
        "--web-port",
        type=_port,
        default=None,
        metavar="PORT",
        help="HTTP port of the web viewer (--serve-web); default: a free one. Fixed ports make an "
        "SSH tunnel simple: ssh -L PORT:127.0.0.1:PORT for both",
    )
    v.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    v.add_argument("--endpoint", action="append", default=[], help="bus endpoint of a run on another host")
    v.add_argument("--image-hz", type=float, default=10.0, help="at most this many images per entity per second")
    v.add_argument(
        "--all-outputs",
        action="store_true",
        help="also follow the small vectors sent every iteration (DM state, commands): the run "
        "then sends them to this viewer too",
    )
    v.add_argument(
        "--priority",
        choices=["idle", "low", "normal"],
        default="idle",
        help="CPU scheduling of the viewer: idle (SCHED_IDLE: only CPU time the run leaves free; "
        "default), low (niceness +10) or normal",
    )
    v.set_defaults(func=_cmd_view)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the ``aosim`` command line.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status: the command's own, 2 on an aosim error (printed on stderr), 130 on an
        interrupt.
    """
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
