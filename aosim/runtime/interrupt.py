"""SIGINT/SIGTERM as a stop request that also cuts a long set-up short.

Between iterations a stop is a flag the loop reads at the next boundary (the iteration in hand
finishes, outputs stay consistent). A stage's ``setup`` (an interaction matrix, a screen of metres)
has no boundary to read a flag at, so while code runs inside :meth:`Interrupt.raising` the signal
handler raises :class:`Interrupted` in the main thread instead: the set-up is abandoned, and the
process writes what it has (``finish("stopped")``) and reports "stopped" like any other stop.

One handler per process: an :class:`Interrupt` entered while another is active shares its event,
so a signal that arrives between two phases (e.g. after the manifest was loaded, before the watch
loop) is never lost.
"""

from __future__ import annotations

import contextlib
import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):
    """Raised in the main thread by SIGINT/SIGTERM while :meth:`Interrupt.raising` is active.

    A BaseException, like KeyboardInterrupt: ``except Exception`` in a stage's set-up must not
    swallow it.

    Parameters
    ----------
    signum : int
        The signal number.
    """

    def __init__(self, signum: int):
        super().__init__(f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


class Interrupt:
    """Turn SIGINT/SIGTERM into a stop request, as a context manager.

    The signals set :attr:`event` (and call ``on_signal()``, if given); the previous handlers come
    back on exit. Only the main thread installs handlers (Python's rule); elsewhere the event exists
    but no signal sets it.

    Parameters
    ----------
    on_signal : callable, optional
        Called with no argument on each signal; an Interrupt nested in another has its on_signal
        called by the outer one (which holds the signal handlers).
    """

    _current: Interrupt | None = None

    def __init__(self, on_signal=None):
        self.on_signal = on_signal
        self.event = threading.Event()
        self.signum: int | None = None
        self._raise = False
        self._old: dict = {}
        self._outer: Interrupt | None = None
        self._inner_calls: list = []  # on_signal of the Interrupts nested in this one

    def __enter__(self) -> Interrupt:
        outer = Interrupt._current
        if outer is not None:
            self._outer = outer
            self.event = outer.event  # one stop request per process
            if self.on_signal is not None:
                outer._inner_calls.append(self.on_signal)
            return self
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
            Interrupt._current = self
        return self

    def __exit__(self, *exc) -> None:
        if self._outer is not None:
            if self.on_signal in self._outer._inner_calls:
                self._outer._inner_calls.remove(self.on_signal)
            return
        for sig, old in self._old.items():
            signal.signal(sig, old)
        if Interrupt._current is self:
            Interrupt._current = None

    def _handle(self, signum, _frame) -> None:
        self.signum = signum
        self.event.set()
        if self.on_signal is not None:
            self.on_signal()
        for call in list(self._inner_calls):
            call()
        if self._raise:
            self._raise = False  # once: the clean-up after it must not be cut short too
            raise Interrupted(signum)

    @contextlib.contextmanager
    def raising(self):
        """Make a signal raise :class:`Interrupted` here (in the main thread) while inside.

        A signal that came before entering raises at once.

        Yields
        ------
        None
            Control passes to the ``with`` body.

        Raises
        ------
        Interrupted
            On SIGINT/SIGTERM, once.
        """
        root = self._outer or self
        if self.event.is_set():
            raise Interrupted(root.signum or signal.SIGINT)
        root._raise = True
        try:
            yield
        finally:
            root._raise = False


def with_unfinished_setups(services: list[str], results: dict) -> dict:
    """Add a "stopped" entry to ``results`` for each service whose set-up the stop cut short.

    Such a service has no figures, but the summary says what happened to it rather than "missing".

    Parameters
    ----------
    services : list of str
        The services of this process.
    results : dict
        ``{service: result}`` (``ProcessRunner.finish``).

    Returns
    -------
    dict
        A copy of ``results`` with an entry for every service.
    """
    out = dict(results)
    for name in services:
        out.setdefault(
            name,
            {
                "sections": {},
                "status": "stopped",
                "iterations": 0,
                "setup": "interrupted",
                "timing": {"step_ms_median": None, "step_ms_mean": None},
            },
        )
    return out
