"""A worker process: runs one process group of a manifest on the bus.

Started by the launcher as ``python -m aosim.runtime.worker CONFIG_JSON``; reports errors and
its final summary as events, so the launcher (possibly on another host) never has to guess.
"""

from __future__ import annotations

import json
import signal
import sys
import traceback
from pathlib import Path

from aosim.errors import AosimError
from aosim.runtime.manifest import load_manifest
from aosim.runtime.control import attach_control
from aosim.runtime.member import Member
from aosim.runtime.scheduler import ProcessRunner
from aosim.runtime.session_plan import Participant


def main(argv: list[str]) -> int:
    cfg = json.loads(argv[0])
    manifest = load_manifest(cfg["manifest"], cfg["overrides"])
    # the launcher decided the calibration length (it may depend on a cache): every process agrees
    manifest.calibration = int(cfg.get("calibration", manifest.calibration))
    me = cfg["process"]
    participants = [Participant(**p) for p in cfg["participants"]]
    services = manifest.processes[me]
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    runner = ProcessRunner(manifest, services, cfg["run_id"], Path(cfg["out_dir"]), log=log)
    member = None
    current = {"service": services[0]}

    def on_lost(name):
        runner._fail(AosimError(f"participant {name} vanished from the bus before finishing (crashed or cut off)"))

    def on_event(msg):
        if msg.get("type") == "error" and msg.get("process") != me:
            runner.request_stop()

    signal.signal(signal.SIGTERM, lambda *_: runner.request_stop())
    signal.signal(signal.SIGINT, lambda *_: runner.request_stop())
    try:
        member = Member(cfg["run_id"], me, participants, manifest.bus, on_event=on_event,
                        on_stop=lambda reason: runner.request_stop(), on_lost=on_lost)
        runner.setup()
        runner.attach(member.bus)
        attach_control(runner, member.bus, manifest, Path(cfg["out_dir"]), log)
        member.announce_ready()
        try:
            member.wait_all_ready(cfg.get("start_timeout_s", 120), abort=runner.stop_event.is_set)
        except AosimError:
            if runner.fatal is not None:
                raise runner.fatal from None  # the reason we aborted (e.g. an out-of-sequence frame)
            raise
        results = runner.run()
        member.event("final", results=results)
        member.event("done")
        return 0
    except BaseException as exc:  # report every failure, with the service it happened in
        message = str(exc) if isinstance(exc, AosimError) else f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, AosimError):
            message += "\n" + traceback.format_exc(limit=8)
        log(f"[{me}] error: {message}")
        partial = {}
        try:
            partial = runner.finish("failed")
        except Exception as fexc:
            log(f"[{me}] could not write partial outputs: {fexc}")
        if member is not None:
            try:
                member.event("error", service=current["service"], message=message, results=partial)
                member.event("done")
            except Exception:
                pass
        return 1
    finally:
        runner.close()
        if member is not None:
            member.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
