"""Progress for long work: the iteration line, the start-up display, a stage's set-up phase.

The iteration line shows rate and ETA; :func:`report_setup` is the hook through which a stage says
what its set-up is doing.

A stage with a long ``setup`` reports its phase with :func:`report_setup`::

    from aosim.runtime.progress import report_setup

    def setup(self, ctx):
        for i, layer in enumerate(self.params.layers):
            report_setup(f"building layer {i + 1} of {len(self.params.layers)}")
            ...

The worker process publishes the latest phase in its set-up heartbeat (docs/startup.md), so the
launcher shows "atmos: setting up atmos (1/1): building layer 2 of 3". Outside a worker (tests of the
physics, single-process runs) the call does nothing; a stage that never calls it still works, and its
heartbeat says which service is setting up.
"""

from __future__ import annotations

import sys
import threading
import time

_reporter = None  # set by the worker process (worker.py) while its stages set up
_reporter_lock = threading.Lock()


def report_setup(phase: str) -> None:
    """Say what this stage's set-up is doing now ("measuring interaction matrix 120/400").

    Cheap (no I/O: the heartbeat thread sends the latest phase), safe from any thread, a no-op
    where no worker listens.

    Parameters
    ----------
    phase : str
        The phase in words (cut to 200 characters).
    """
    fn = _reporter
    if fn is not None:
        fn(str(phase)[:200])


def set_setup_reporter(fn) -> None:
    """Install (or with None remove) the process's receiver of :func:`report_setup` phases.

    Parameters
    ----------
    fn : callable or None
        Takes the phase (str); None removes the receiver.
    """
    global _reporter
    with _reporter_lock:
        _reporter = fn


class Progress:
    """Show the progress line of a run: the start-up display, then the iterations.

    The start-up display is :meth:`setup`; the calibration iterations (if any) are their own phase
    before the loop's. :meth:`update` takes the count of iterations finished so far (calibration
    included) and shows ``calibration 120/482`` then ``40/500`` loop iterations, each phase with its
    own rate and ETA (``-- it/s`` until the phase has a rate). A terminal gets one line rewritten in
    place; other output (a log, CI) a line when a phase starts, every PLAIN_EVERY_S seconds while it
    runs, and at the end.

    Parameters
    ----------
    label : str
        The run's name, shown as ``[label]``.
    total : int
        Every iteration, calibration included.
    stream : file-like, default sys.stderr
        Where the lines go (a terminal if its ``isatty()`` says so).
    enabled : bool, default True
        False shows nothing.
    calibration : int, default 0
        How many of the iterations are calibration (they come first).
    clock : callable, default time.monotonic
        Returns the time in seconds.
    """

    # when output is not a terminal, a start-up line at most this often (and at least as often)
    SETUP_PLAIN_EVERY_S = 5.0
    # ... and an iteration line at most this often (and at least as often, while iterations finish)
    PLAIN_EVERY_S = 5.0

    def __init__(
        self,
        label: str,
        total: int,
        stream=sys.stderr,
        enabled: bool = True,
        calibration: int = 0,
        clock=time.monotonic,
    ):
        self.label, self.total, self.stream, self.enabled = label, int(total), stream, enabled
        self.calibration = max(0, min(int(calibration), self.total))
        self.clock = clock
        self.t0 = clock()
        self.tty = getattr(stream, "isatty", lambda: False)()
        self._mark = (self.t0, 0)  # (time, iterations done) of the current phase's first report
        self._phase: str | None = None  # "calibration" | "loop" of the last update
        self._printed: tuple[str, int, float] | None = None  # (phase, done, time) of the last line written
        self._width = 0
        self._setup_t0 = self.t0
        self._setup_print = None  # when the last start-up line was written (None: none yet)
        self._setup_width = 0

    def phase_of(self, done: int) -> str:
        """Return the phase the run is in after ``done`` iterations.

        Parameters
        ----------
        done : int
            Iterations finished (calibration included).

        Returns
        -------
        str
            ``"calibration"`` or ``"loop"``.
        """
        return "calibration" if done < self.calibration else "loop"

    def line(self, done: int, now: float) -> str:
        """Return the progress text for ``done`` iterations finished at ``now`` (no I/O).

        Parameters
        ----------
        done : int
            Iterations finished (calibration included).
        now : float
            The time, in seconds of ``clock``.

        Returns
        -------
        str
            ``[label] [calibration ]shown/of  R it/s  ETA T s``.
        """
        phase = self.phase_of(done)
        if phase == "calibration":
            shown, of, what = done, self.calibration, "calibration "
        else:
            shown, of, what = done - self.calibration, self.total - self.calibration, ""
        t_mark, k_mark = self._mark
        rate = (done - k_mark) / (now - t_mark) if done > k_mark and now > t_mark else None
        if rate is None:
            figures = "     -- it/s  ETA     -- s" if shown < of else ""
        else:
            figures = f"{rate:7.1f} it/s  ETA {(of - shown) / rate:6.1f} s"
        return f"[{self.label}] {what}{shown}/{of}  {figures}".rstrip()

    def update(self, done: int) -> None:
        """Show that ``done`` iterations have finished.

        Parameters
        ----------
        done : int
            Iterations finished (calibration included).
        """
        if not self.enabled or self.total <= 0:
            return
        now = self.clock()
        done = max(0, min(int(done), self.total))
        if done == 0:  # nothing finished yet (set-up, or the first iteration running)
            return
        phase = self.phase_of(done)
        if phase != self._phase:  # a phase's rate runs from its first report
            if self._phase == "calibration":
                self._calibration_done(now)
            self._phase, self._mark = phase, (now, done)
        line = self.line(done, now)
        last = self._printed
        if self.tty:
            if last is None or now - last[2] > 0.1 or done == self.total or phase != last[0]:
                self.stream.write("\r" + line.ljust(self._width))
                self.stream.flush()
                self._width = max(self._width, len(line))
                self._printed = (phase, done, now)
        elif (
            last is None
            or phase != last[0]
            or (done == self.total and last[1] != done)
            or (done != last[1] and now - last[2] >= self.PLAIN_EVERY_S)
        ):
            self.stream.write(line + "\n")
            self.stream.flush()
            self._printed = (phase, done, now)

    def _calibration_done(self, now: float) -> None:
        """Write the calibration's closing line (it stays on a terminal): ``calibration N/N  R it/s  done``."""
        t_mark, k_mark = self._mark
        rate = (self.calibration - k_mark) / (now - t_mark) if self.calibration > k_mark and now > t_mark else None
        line = (
            f"[{self.label}] calibration {self.calibration}/{self.calibration}  "
            + (f"{rate:7.1f} it/s  " if rate is not None else "")
            + "done"
        )
        self.stream.write(("\r" + line.ljust(self._width) if self.tty else line) + "\n")
        self.stream.flush()
        self._width = 0

    def setup(self, waiting: list[tuple[str, str]], ready: int, total: int) -> None:
        """Show the start-up display while the run starts.

        A terminal gets one line rewritten in place; a log a line every SETUP_PLAIN_EVERY_S seconds.

        Parameters
        ----------
        waiting : list of tuple of (str, str)
            ``(participant, latest phase)`` of those not ready yet.
        ready : int
            Participants ready.
        total : int
            Participants of the run.
        """
        if not self.enabled:
            return
        now = self.clock()
        who = "; ".join(f"{name}: {phase}" for name, phase in waiting) or "-"
        line = f"[{self.label}] starting {now - self._setup_t0:5.0f} s, {ready}/{total} ready; setting up: {who}"
        if self.tty:
            if self._setup_print is None or now - self._setup_print >= 0.2:
                line = line[: max(40, _columns() - 1)]
                self.stream.write("\r" + line.ljust(self._setup_width))
                self.stream.flush()
                self._setup_width, self._setup_print = max(len(line), self._setup_width), now
        elif (
            self._setup_print is None
            and now - self._setup_t0 >= 1.0
            or (self._setup_print is not None and now - self._setup_print >= self.SETUP_PLAIN_EVERY_S)
        ):
            self.stream.write(line + "\n")
            self.stream.flush()
            self._setup_print = now

    def setup_done(self, total: int) -> None:
        """Say how long start-up took, every participant being ready; the iteration clock starts now.

        Parameters
        ----------
        total : int
            Participants of the run.
        """
        now = self.clock()
        if self.enabled:
            end = "\r" + " " * self._setup_width + "\r" if self.tty and self._setup_width else ""
            self.stream.write(
                f"{end}[{self.label}] all {total} participants ready after {now - self._setup_t0:.1f} s\n"
            )
            self.stream.flush()
        self.t0 = now

    def close(self) -> None:
        """End the line rewritten in place on a terminal."""
        if self.enabled and self.tty and (self._printed is not None or self._setup_width):
            self.stream.write("\n")
            self.stream.flush()


def _columns() -> int:
    import shutil

    return shutil.get_terminal_size((120, 24)).columns
