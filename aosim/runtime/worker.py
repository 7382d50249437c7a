"""A worker process: runs one process group of a manifest on the bus.

Started by the launcher as ``python -m aosim.runtime.worker CONFIG_JSON``; reports errors and
its final summary as events, so the launcher (possibly on another host) never has to guess.
It joins the bus first and, until the start barrier passes, publishes a set-up heartbeat saying
what it is doing (member.py, docs/startup.md): a set-up of minutes is waited for, not timed out.
"""

from __future__ import annotations

import json
import signal
import sys
import time
import traceback
from pathlib import Path

from aosim.errors import AosimError
from aosim.compose.manifest import BusSettings, load_manifest
from aosim.transport.member import Member, heartbeat_period
from aosim.runtime.progress import set_setup_reporter
from aosim.transport.session_plan import Participant


class SetupPhase:
    """What this process is doing before the barrier, as the heartbeat says it.

    ``step`` is the runtime's own phase; while the stages set up, the service setting up now is the
    first of ``runner.local`` that ``runner.stages`` does not hold yet (ProcessRunner.setup adds each
    stage once its setup returned), and a stage's own :func:`~aosim.runtime.progress.report_setup`
    text is shown while that same service is the one setting up."""

    def __init__(self):
        self.step = "starting"
        self.runner = None
        self._stage = (None, "")     # (service, text) of the latest report_setup

    def current_service(self) -> str | None:
        r = self.runner
        if r is None or self.step != "setup":
            return None
        return next((n for n in r.local if n not in r.stages), None)

    def report(self, text: str) -> None:
        self._stage = (self.current_service(), text)

    def __call__(self) -> str:
        svc = self.current_service()
        if svc is None:
            return self.step
        r = self.runner
        text = f"setting up {svc} ({r.local.index(svc) + 1}/{len(r.local)})"
        reported_by, said = self._stage
        return f"{text}: {said}" if reported_by == svc and said else text


def main(argv: list[str]) -> int:  # noqa: C901 (known: issue #18 item 5 breaks it up)
    t_start = time.monotonic()
    cfg = json.loads(argv[0])
    me = cfg["process"]
    participants = [Participant(**p) for p in cfg["participants"]]
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    manifest = runner = member = None
    pending: list = []           # stop requests / failures that came before the runner existed
    phase = SetupPhase()

    def stop(exc=None):
        if runner is None:
            pending.append(exc)
        elif exc is None:
            runner.request_stop()
        else:
            runner.fail(exc)

    def on_lost(name):
        stop(AosimError(f"participant {name} vanished from the bus before finishing (crashed or cut off)"))

    def on_event(msg):
        if msg.get("type") == "error" and msg.get("process") != me:
            stop()

    signal.signal(signal.SIGTERM, lambda *_: stop())
    signal.signal(signal.SIGINT, lambda *_: stop())
    try:
        if "bus" not in cfg:   # a launcher that sends no bus settings: they come from the manifest
            manifest = load_manifest(cfg["manifest"], cfg["overrides"])
        bus = BusSettings(**cfg["bus"]) if "bus" in cfg else manifest.bus
        member = Member(cfg["run_id"], me, participants, bus, on_event=on_event,
                        on_stop=lambda reason: stop(), on_lost=on_lost)
        phase.step = "loading the manifest (importing service code)"
        member.start_heartbeat(phase, heartbeat_period(cfg.get("setup_silence_s", 60.0)))
        if manifest is None:
            manifest = load_manifest(cfg["manifest"], cfg["overrides"])
        # the launcher compiled the plan (the calibration length may depend on a cache): every process
        # runs the same one
        from aosim.compose.plan import Plan, compile_plan
        plan = Plan.from_bytes(Path(cfg["plan"]).read_bytes()) if "plan" in cfg else compile_plan(manifest)
        from aosim.control.queryables import attach_control      # after the heartbeat: heavy imports
        from aosim.runtime.scheduler import ProcessRunner
        runner = ProcessRunner(manifest, manifest.processes[me], cfg["run_id"], Path(cfg["out_dir"]), log=log,
                               plan=plan)
        for exc in pending:
            stop(exc)
        phase.runner, phase.step = runner, "setup"
        set_setup_reporter(phase.report)
        runner.setup()
        set_setup_reporter(None)
        phase.step = "attaching to the bus"
        runner.attach(member.bus)
        attach_control(runner, member.bus, manifest, Path(cfg["out_dir"]), log)
        member.announce_ready()
        phase.step = "ready; waiting for the others"
        try:
            member.wait_all_ready(manifest.run.start_timeout_s, abort=runner.stop_event.is_set,
                                  silence_s=manifest.run.setup_silence_s, since=t_start)
        except AosimError:
            if runner.fatal is not None:
                raise runner.fatal from None  # the reason we aborted (e.g. an out-of-sequence frame)
            if not runner.stop_event.is_set():
                raise                         # a participant gone or silent, or run.start_timeout_s
            # asked to stop before the start (Ctrl-C, or another participant failed and says why):
            # stopped, like a stop between two iterations, not one more error
            results = runner.finish("stopped")
        else:
            member.stop_heartbeat()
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
        if runner is not None:
            try:
                partial = runner.finish("failed")
            except Exception as fexc:
                log(f"[{me}] could not write partial outputs: {fexc}")
        if member is not None:
            try:
                # the service that failed: named by the error, or the one setting up; None when the
                # failure is not one service's (the bus, a lost frame, a participant gone)
                service = getattr(exc, "service", None) or phase.current_service()
                member.event("error", service=service, message=message, results=partial)
                member.event("done")
            except Exception:
                pass
        return 1
    finally:
        set_setup_reporter(None)
        if runner is not None:
            runner.close()
        if member is not None:
            member.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
