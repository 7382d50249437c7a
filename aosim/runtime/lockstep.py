"""The lockstep rules of one process's stages: pure bookkeeping, no I/O, no threads, no clock.

Iteration k of a stage reads, on an input wired with delay d, the frame of iteration k − d (none
while k − d < 0: a feedback that has not produced anything yet). Stages of the process run in the
plan's order. A producer with consumers in other processes may start iteration k only when each of
them has finished k − window (credits), which bounds memory and keeps a zero-copy slot from being
reused while a reader holds it. What a local consumer reads later (a delayed edge) stays in the
history exactly as long as its largest delay needs it; a frame from another process is released once
the most delayed local consumer has used it.

:class:`Lockstep` decides; the runner (``scheduler.ProcessRunner``) waits, steps the stages and
moves frames. Unit-tested without a process or a bus (``tests/runtime/test_lockstep.py``).
"""

from __future__ import annotations

from collections import defaultdict
from typing import Mapping

Port = tuple[str, str]  # (service, output port)


class Lockstep:
    """Order, delays, history and credits of the ``services`` of one process.

    Parameters
    ----------
    order : sequence of str
        Every service of the run in execution order (``Plan.order``).
    services : iterable of str
        The services of this process.
    inputs : mapping
        service -> input port -> sequence of edges (``.source``, ``.port``, ``.delay`` iterations),
        at least for the services of this process.
    consumers : mapping
        (service, port) -> sequence of (consumer, input port, delay) (``Plan.consumers``).
    window : int
        Credits: iterations a producer may run ahead of its slowest remote consumer (``bus.window``).
    """

    def __init__(self, order, services, inputs: Mapping, consumers: Mapping, window: int):
        mine = set(services)
        self.local: list[str] = [n for n in order if n in mine]
        self.local_set = frozenset(self.local)
        self.window = int(window)
        self.inputs = {n: {port: tuple(edges) for port, edges in inputs[n].items()} for n in self.local}
        # per local service: the consumers of its outputs that run elsewhere (credits come from them)
        remote: dict[str, set] = {n: set() for n in self.local}
        # how long a local output is needed here: the largest delay among local consumers
        self.keep: dict[Port, int] = {}
        for (src, port), lst in consumers.items():
            for c, _inp, d in lst:
                if src in remote and c not in self.local_set:
                    remote[src].add(c)
                if c in self.local_set:
                    self.keep[(src, port)] = max(self.keep.get((src, port), 0), int(d))
        self.remote_consumers = {n: tuple(sorted(cs)) for n, cs in remote.items()}
        # local outputs with a consumer elsewhere: they go on the bus
        self._sent = frozenset(
            (src, port)
            for (src, port), lst in consumers.items()
            if src in self.local_set and any(c not in self.local_set for c, _i, _d in lst)
        )
        self.all_remote_consumers = tuple(sorted({c for cs in remote.values() for c in cs}))
        # frames from other processes, released once the most delayed local consumer used them
        self.remote_delay = {key: d for key, d in self.keep.items() if key[0] not in self.local_set}
        self.remote_sources: list[Port] = sorted(
            {
                (e.source, e.port)
                for n in self.local
                for edges in self.inputs[n].values()
                for e in edges
                if e.source not in self.local_set
            }
        )
        self.progress: dict[str, int] = defaultdict(lambda: -1)  # service -> last finished iteration
        self._history: dict[Port, dict[int, object]] = defaultdict(dict)

    # ------------------------------------------------------------ inputs
    @staticmethod
    def source_iteration(edge, k: int) -> int | None:
        """Return the iteration of ``edge``'s source that iteration ``k`` reads.

        Parameters
        ----------
        edge : aosim.compose.manifest.Edge
            An input edge (``.delay`` in iterations).
        k : int
            The reading stage's iteration.

        Returns
        -------
        int or None
            ``k - edge.delay``; None before the source's first iteration.
        """
        j = k - edge.delay
        return j if j >= 0 else None

    def is_local(self, service: str) -> bool:
        """Tell whether a service runs in this process.

        Parameters
        ----------
        service : str
            The service's name.

        Returns
        -------
        bool
            True for a service of this process.
        """
        return service in self.local_set

    def record(self, key: Port, k: int, frame) -> None:
        """Keep output ``key`` of iteration ``k`` for local consumers (only if one reads it).

        Parameters
        ----------
        key : tuple of (str, str)
            The output's ``(service, port)``.
        k : int
            The frame's iteration.
        frame : object
            The frame to keep.
        """
        self._history[key][k] = frame

    def history(self, key: Port, j: int):
        """Return the recorded frame of ``key`` at iteration ``j``.

        Parameters
        ----------
        key : tuple of (str, str)
            The output's ``(service, port)``.
        j : int
            The frame's iteration.

        Returns
        -------
        object
            The frame :meth:`record` kept.

        Raises
        ------
        KeyError
            When it was not recorded or was forgotten.
        """
        return self._history[key][j]

    def read_elsewhere(self, key: Port) -> bool:
        """Tell whether a consumer of local output ``key`` runs in another process.

        Parameters
        ----------
        key : tuple of (str, str)
            The output's ``(service, port)``.

        Returns
        -------
        bool
            True when the output goes on the bus.
        """
        return key in self._sent

    def keeps(self, key: Port) -> bool:
        """Tell whether a local consumer reads output ``key``.

        Parameters
        ----------
        key : tuple of (str, str)
            The output's ``(service, port)``.

        Returns
        -------
        bool
            True when the history keeps it.
        """
        return key in self.keep

    def needs_copy(self, key: Port) -> bool:
        """Tell whether output ``key`` is read after its producer's next step (a delayed local edge).

        The stage may reuse its array by then, so the history holds a copy.

        Parameters
        ----------
        key : tuple of (str, str)
            The output's ``(service, port)``.

        Returns
        -------
        bool
            True when a local consumer reads it with a delay ≥ 1.
        """
        return self.keep.get(key, 0) > 0

    def forget(self, k: int) -> None:
        """Drop the history no local consumer reads any more, after iteration ``k``.

        Parameters
        ----------
        k : int
            The iteration just finished.
        """
        for key, hist in self._history.items():
            for j in [j for j in hist if j < k - self.keep[key]]:
                del hist[j]

    def release_through(self, src: Port, k: int) -> int:
        """Return the last iteration of remote ``src`` whose frames may be released after iteration ``k``.

        Parameters
        ----------
        src : tuple of (str, str)
            The remote source's ``(service, port)``.
        k : int
            The iteration just finished.

        Returns
        -------
        int
            Frames of ``src`` up to this iteration may be released.
        """
        return k - self.remote_delay[src]

    # ------------------------------------------------------------ credits
    def note_progress(self, service: str, k: int) -> bool:
        """Note that ``service`` finished iteration ``k``.

        Parameters
        ----------
        service : str
            The service's name.
        k : int
            The iteration it finished.

        Returns
        -------
        bool
            True if that is news (later than known).
        """
        if k > self.progress[service]:
            self.progress[service] = k
            return True
        return False

    def may_start(self, service: str, k: int) -> bool:
        """Tell whether local ``service`` has the credits for iteration ``k``.

        Parameters
        ----------
        service : str
            A service of this process.
        k : int
            The iteration it would start.

        Returns
        -------
        bool
            True when each remote consumer has finished ``k - window``.
        """
        floor = k - self.window
        return all(self.progress[c] >= floor for c in self.remote_consumers[service])

    def drained(self, n: int) -> bool:
        """Tell whether every remote consumer has finished the last of ``n`` iterations (nothing in flight).

        Parameters
        ----------
        n : int
            The number of iterations run.

        Returns
        -------
        bool
            True when each remote consumer has finished iteration ``n - 1``.
        """
        return all(self.progress[c] >= n - 1 for c in self.all_remote_consumers)
