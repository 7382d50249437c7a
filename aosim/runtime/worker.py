"""A worker process: runs one process group of a manifest on the bus.

Started by the launcher as ``python -m aosim.runtime.worker CONFIG_JSON``; reports errors and
its final summary as events, so the launcher (possibly on another host) never has to guess.
It joins the bus first and, until the start barrier passes, publishes a set-up heartbeat saying
what it is doing (member.py, docs/startup.md): a set-up of minutes is waited for, not timed out.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING

from aosim.errors import AosimError
from aosim.compose.handoff import part_file, read_part
from aosim.compose.manifest import BusSettings, load_manifest
from aosim.transport.member import Member, heartbeat_period
from aosim.runtime import orphan
from aosim.runtime.interrupt import Interrupt, Interrupted, with_unfinished_setups
from aosim.runtime.progress import set_setup_reporter
from aosim.runtime.watchdog import describe
from aosim.transport.session_plan import Participant
from aosim.transport.trust import Tls
from aosim.control.registry import participant_session_trust

if TYPE_CHECKING:  # imported where they are used, after the heartbeat started (heavy imports)
    from aosim.compose.manifest import Manifest
    from aosim.compose.plan import Plan
    from aosim.runtime.scheduler import ProcessRunner


class SetupPhase:
    """Say what this process is doing before the barrier, as the heartbeat says it.

    ``step`` is the runtime's own phase; while the stages set up, the service setting up now is the
    first of ``runner.local`` that ``runner.stages`` does not hold yet (ProcessRunner.setup adds each
    stage once its setup returned), and a stage's own :func:`~aosim.runtime.progress.report_setup`
    text is shown while that same service is the one setting up. Calling it returns the phase in
    words.
    """

    def __init__(self):
        self.step = "starting"
        self.runner: ProcessRunner | None = None
        self._stage: tuple[str | None, str] = (None, "")  # (service, text) of the latest report_setup

    def current_service(self) -> str | None:
        """Return the service setting up now.

        Returns
        -------
        str or None
            The first of ``runner.local`` not set up yet; None outside the set-up step.
        """
        r = self.runner
        if r is None or self.step != "setup":
            return None
        return next((n for n in r.local if n not in r.stages), None)

    def report(self, text: str) -> None:
        """Take a stage's :func:`~aosim.runtime.progress.report_setup` text.

        Parameters
        ----------
        text : str
            The phase in words, shown while the same service is the one setting up.
        """
        self._stage = (self.current_service(), text)

    def __call__(self) -> str:
        if self.step == "running":  # after the barrier the heartbeat feeds the stall watchdog
            return describe(self.runner.activity if self.runner is not None else None)
        svc = self.current_service()
        if svc is None:
            return self.step
        r = self.runner
        assert r is not None  # a service sets up only in a runner
        text = f"setting up {svc} ({r.local.index(svc) + 1}/{len(r.local)})"
        reported_by, said = self._stage
        return f"{text}: {said}" if reported_by == svc and said else text


class _Worker:
    """Run one worker process: join the bus, build the runner, run, report.

    The runner is built from the launcher's plan; the worker waits at the start barrier, runs, and
    reports its results or its failure as events.
    """

    def __init__(self, cfg: dict):
        self.t_start = time.monotonic()
        self.cfg = cfg
        self.me = cfg["process"]
        self.participants = [Participant(**p) for p in cfg["participants"]]
        self.manifest: Manifest | None = None
        self.runner: ProcessRunner | None = None
        self.member: Member | None = None
        self.pending: list = []  # stop requests / failures that came before the runner existed
        self.phase = SetupPhase()
        self.interrupt = Interrupt(on_signal=self.stop)
        self.plan: Plan | None = None
        # the launcher of this host: if it vanishes, this worker stops and writes what it has (orphan.py)
        self.host = next(p.host for p in self.participants if p.name == self.me)
        self.launcher = orphan.launcher_name(self.host)
        self.orphaned = False

    @staticmethod
    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    # ------------------------------------------------------- stop requests
    def stop(self, exc=None) -> None:
        if self.runner is None:
            self.pending.append(exc)
        elif exc is None:
            self.runner.request_stop()
        else:
            self.runner.fail(exc)

    def on_lost(self, name: str) -> None:
        if name == self.launcher:
            self.orphaned = True
            self.log(f"[{self.me}] the launcher ({name}) is gone: stopping, writing outputs and the partial summary")
            os.kill(os.getpid(), signal.SIGTERM)  # a stop like Ctrl-C's: at once if still setting up
            return
        self.stop(
            AosimError(
                f"participant {name} left the bus before finishing (its process died, stopped "
                f"responding for longer than bus.lease_ms, or its link was cut)"
            )
        )

    def record_orphan(self, results: dict, error: str | None = None) -> None:
        """With the launcher gone: this process's results and the partial summary (orphan.py)."""
        if self.manifest is None or self.plan is None:
            return  # nothing was set up: nothing to write
        try:
            path = orphan.record(
                self.manifest,
                self.plan,
                self.cfg["run_id"],
                Path(self.cfg["out_dir"]),
                self.me,
                self.host,
                results,
                time.monotonic() - self.t_start,
                error,
            )
            self.log(f"[{self.me}] wrote its outputs" + (f" and {path}" if path else ""))
        except Exception as exc:
            self.log(f"[{self.me}] could not write the partial summary: {type(exc).__name__}: {exc}")

    def on_event(self, msg: dict) -> None:
        if msg.get("type") == "error" and msg.get("process") != self.me:
            self.stop()

    # ------------------------------------------------------------- phases
    def join(self) -> None:
        """Join the bus and heartbeat before the heavy imports (the launcher sees us set up)."""
        cfg = self.cfg
        if "bus" in cfg:
            bus = BusSettings(**cfg["bus"])
        else:  # a launcher that sends no bus settings: they come from the manifest
            self.manifest = load_manifest(cfg["manifest"], cfg["overrides"])
            bus = self.manifest.bus
        tls = Tls(**cfg["tls"]) if cfg.get("tls") else None
        self.member = Member(
            cfg["run_id"],
            self.me,
            self.participants,
            bus,
            on_event=self.on_event,
            on_stop=lambda reason: self.stop(),
            on_lost=self.on_lost,
            trust=participant_session_trust(cfg.get("trust"), tls, cfg.get("isolation"), self.me),
        )
        self.phase.step = "loading the manifest (importing service code)"
        self.member.start_heartbeat(self.phase, heartbeat_period(cfg.get("setup_silence_s", 60.0)))

    def build(self):
        """Build the runner of this process's services, set up and attached to the bus."""
        cfg = self.cfg
        if self.manifest is None:  # the launcher's validated manifest, this process's stages only
            self.manifest = (
                read_part(part_file(cfg["parts"], self.me))
                if "parts" in cfg
                else load_manifest(cfg["manifest"], cfg["overrides"])
            )
        # the launcher compiled the plan (the calibration length may depend on a cache): every process
        # runs the same one
        from aosim.compose.plan import Plan, compile_plan

        plan = self.plan = (
            Plan.from_bytes(Path(cfg["plan"]).read_bytes()) if "plan" in cfg else compile_plan(self.manifest)
        )
        from aosim.control.queryables import attach_control  # after the heartbeat: heavy imports
        from aosim.runtime.scheduler import ProcessRunner

        runner = self.runner = ProcessRunner(
            self.manifest,
            self.manifest.processes[self.me],
            cfg["run_id"],
            Path(cfg["out_dir"]),
            log=self.log,
            plan=plan,
        )
        for exc in self.pending:
            self.stop(exc)
        self.phase.runner, self.phase.step = runner, "setup"
        set_setup_reporter(self.phase.report)
        with self.interrupt.raising():  # SIGTERM/SIGINT cut a long set-up short (interrupt.py)
            runner.setup()
        if cfg.get("resume"):  # continue a run from its checkpoint (aosim.runtime.checkpoint)
            from aosim.runtime.checkpoint import restore_runner

            self.phase.step = "restoring the checkpoint"
            restore_runner(runner, Path(cfg["resume"]["dir"]), int(cfg["resume"]["iteration"]))
        set_setup_reporter(None)
        self.phase.step = "attaching to the bus"
        assert self.member is not None  # join() came first
        runner.attach(self.member.bus)
        attach_control(runner, self.member.bus, self.manifest, Path(cfg["out_dir"]), self.log)
        return runner

    def run(self) -> dict:
        """Pass the start barrier and run; the results (``stopped`` if asked to stop before the start)."""
        runner, member, manifest = self.runner, self.member, self.manifest
        assert runner is not None and member is not None and manifest is not None  # join() and build() came first
        member.announce_ready()
        self.phase.step = "ready; waiting for the others"
        try:
            member.wait_all_ready(
                manifest.run.start_timeout_s,
                abort=runner.stop_event.is_set,
                silence_s=manifest.run.setup_silence_s,
                since=self.t_start,
            )
        except AosimError:
            if runner.fatal is not None:
                raise runner.fatal from None  # the reason we aborted (e.g. an out-of-sequence frame)
            if not runner.stop_event.is_set():
                raise  # a participant gone or silent, or run.start_timeout_s
            # asked to stop before the start (Ctrl-C, or another participant failed and says why):
            # stopped, like a stop between two iterations, not one more error
            return runner.finish("stopped")
        self.phase.step = "running"  # the heartbeat goes on, saying what the loop does (watchdog.py)
        return runner.run()

    def report_failure(self, exc: BaseException) -> None:
        """Log the failure and send it as an error event naming the service it happened in."""
        message = str(exc) if isinstance(exc, AosimError) else f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, AosimError):
            message += "\n" + traceback.format_exc(limit=8)
        self.log(f"[{self.me}] error: {message}")
        partial: dict = {}
        if self.runner is not None:
            try:
                partial = self.runner.finish("failed")
            except Exception as fexc:
                self.log(f"[{self.me}] could not write partial outputs: {fexc}")
        if self.orphaned:
            self.record_orphan(partial, message)
        if self.member is not None:
            try:
                # the service that failed: named by the error, or the one setting up; None when the
                # failure is not one service's (the bus, a lost frame, a participant gone)
                service = getattr(exc, "service", None) or self.phase.current_service()
                self.member.event("error", service=service, message=message, results=partial)
                self.member.event("done")
            except Exception:
                pass

    def close(self) -> None:
        set_setup_reporter(None)
        if self.runner is not None:
            self.runner.close()
        if self.member is not None:
            self.member.close()


def main(argv: list[str]) -> int:
    """Run a worker process (``python -m aosim.runtime.worker CONFIG``).

    Parameters
    ----------
    argv : list of str
        ``[CONFIG]``: the launcher's JSON config of this worker (``Workers.start``).

    Returns
    -------
    int
        The exit status: 0 when the results were reported, 1 after a failure (reported as an
        error event).
    """
    worker = _Worker(json.loads(argv[0]))
    with worker.interrupt:  # SIGTERM/SIGINT: stop (at the next iteration, or now if setting up)
        try:
            worker.join()
            try:
                worker.build()
            except Interrupted:  # stopped during set-up: what was set up writes what it has
                set_setup_reporter(None)
                runner = worker.runner
                results = with_unfinished_setups(runner.local, runner.finish("stopped")) if runner is not None else {}
            else:
                results = worker.run()
            if worker.orphaned:
                worker.record_orphan(results)
            assert worker.member is not None  # join() made it
            worker.member.event("final", results=results)
            worker.member.event("done")
            return 0
        except BaseException as exc:  # report every failure, with the service it happened in
            worker.report_failure(exc)
            return 1
        finally:
            worker.close()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
