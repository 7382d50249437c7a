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
    """At most one pass per key per ``1 / rate_hz`` seconds (``rate_hz`` 0: never)."""

    def __init__(self, rate_hz: float):
        self.period = 1.0 / rate_hz if rate_hz > 0 else float("inf")
        self.last: dict[str, float] = {}

    def due(self, key: str, now: float) -> bool:
        """Whether ``key`` may pass at ``now`` (monotonic s); if so, the next pass is a period later."""
        if now - self.last.get(key, -1e18) < self.period:
            return False
        self.last[key] = now
        return True


class Following:
    """The viewer's subscriptions to the run's view keys.

    bus: the viewer's :class:`~aosim.transport.attach.Attachment`; intake: the subscriber callback
    (``intake.Intake``); all_outputs: never narrow; log: ``log(text)``.
    """

    def __init__(self, bus, intake, all_outputs: bool, log):
        self.bus, self.intake, self.log = bus, intake, log
        self.keys = [keys.views()]  # every output until narrowed
        self.subscribers = [bus.subscribe(keys.views(), intake)]
        self.narrowed = all_outputs
        self.paused = False

    def narrow_when_known(self, now: float, discovery_s: float) -> None:
        """Once no new key appeared for ``discovery_s``: follow every output but the small vectors."""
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
        """Leave the bus (``paused``) or come back, keeping the recording. Zenoh stops delivering at
        once; the run stops building the frames within 0.5 s (its subscriber check) and, on resume,
        sends again within 0.5 s + bus.view_interval_s."""
        if paused == self.paused:
            return
        self.paused = paused
        self._resubscribe([] if paused else self.keys)
        self.log(f"aosim view: {'paused (SIGUSR2 resumes)' if paused else 'resumed'}")

    def _resubscribe(self, wanted: list[str]) -> None:
        """Subscribe to each of ``wanted`` first, then undeclare the old subscribers (so no frame of a
        key kept is missed in between)."""
        new = [self.bus.subscribe(key, self.intake) for key in wanted]
        for sub in self.subscribers:
            sub.undeclare()
        self.subscribers = new
