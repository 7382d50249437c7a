"""How much of a run a viewer takes: image rates, and which view keys it follows at all.

An image entity is logged at most ``image_hz`` times per second of wall time (:class:`RateGate`);
frames that come faster are skipped before they are even copied out of Zenoh. Once the run's outputs
are known (DISCOVERY_S after the last new one), small vectors published every iteration that nothing
plots as a time series (DM state, reconstructor commands) are dropped from the subscription, so the run
stops encoding and sending them (:class:`Following`); a paused viewer follows nothing.
"""

from __future__ import annotations

from aosim.transport import keys


class RateGate:
    """Let at most one pass per key per ``1 / rate_hz`` seconds through.

    Parameters
    ----------
    rate_hz : float
        Passes per second per key; 0 (or less): never.
    """

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz if rate_hz > 0 else float("inf")
        self.last: dict[str, float] = {}

    def due(self, key: str, now: float) -> bool:
        """Tell whether ``key`` may pass at ``now``; if so, the next pass is a period later.

        Parameters
        ----------
        key : str
            The entity's key.
        now : float
            The time, in monotonic seconds.

        Returns
        -------
        bool
            True when a period has passed since its last pass.
        """
        if now - self.last.get(key, -1e18) < self.period:
            return False
        self.last[key] = now
        return True


class Following:
    """Hold the viewer's subscriptions to the run's view keys.

    Parameters
    ----------
    bus : aosim.transport.attach.Attachment
        The viewer's bus session.
    intake : aosim.viewer.intake.Intake
        The subscriber callback.
    all_outputs : bool
        Never narrow.
    log : callable
        ``log(text)``.
    """

    def __init__(self, bus, intake, all_outputs: bool, log):
        self.bus, self.intake, self.log = bus, intake, log
        self.keys = [keys.views()]  # every output until narrowed
        self.subscribers = [bus.subscribe(keys.views(), intake)]
        self.narrowed = all_outputs
        self.paused = False

    def narrow_when_known(self, now: float, discovery_s: float) -> None:
        """Follow every output but the small vectors, once no new key appeared for ``discovery_s``.

        Parameters
        ----------
        now : float
            The time, in monotonic seconds.
        discovery_s : float
            Seconds without a new key after which the run's outputs are known.
        """
        if self.narrowed or self.intake.discovered_t is None or now - self.intake.discovered_t <= discovery_s:
            return
        self.narrowed = True
        with self.intake.lock:
            classes = dict(self.intake.classes)
        skip = sorted(rel for rel, c in classes.items() if c == "small")
        self.log(f"aosim view: following {len(classes) - len(skip)} outputs")
        if not skip:
            return
        self.keys = [keys.view(*rel.split("/", 1)) for rel, c in sorted(classes.items()) if c != "small"]
        if not self.paused:
            self._resubscribe(self.keys)
        self.log(
            f"aosim view: not following {', '.join(skip)} (per-iteration vectors; "
            "all_outputs=True shows them); outputs that appear later are not seen"
        )

    def pause(self, paused: bool) -> None:
        """Leave the bus (``paused``) or come back, keeping the recording.

        Zenoh stops delivering at once; the run stops building the frames within 0.5 s (its
        subscriber check) and, on resume, sends again within 0.5 s + bus.view_interval_s.

        Parameters
        ----------
        paused : bool
            True leaves the bus, False comes back.
        """
        if paused == self.paused:
            return
        self.paused = paused
        self._resubscribe([] if paused else self.keys)
        self.log(f"aosim view: {'paused (SIGUSR2 resumes)' if paused else 'resumed'}")

    def _resubscribe(self, wanted: list[str]) -> None:
        """Subscribe to each of ``wanted`` first, then undeclare the old subscribers.

        So no frame of a key kept is missed in between.
        """
        new = [self.bus.subscribe(key, self.intake) for key in wanted]
        for sub in self.subscribers:
            sub.undeclare()
        self.subscribers = new
