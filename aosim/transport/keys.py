"""The one key scheme of a run's bus: every key is built here, nowhere else.

All keys live under ``aosim/<run_id>/``. The functions below give a key *relative* to that root
("data/wfs/slopes"), which a :class:`~aosim.transport.bus.Bus` puts under its run; :func:`under`
gives the absolute key for a session that is not a run's Bus (a client, a viewer).

=================================  ===========================================================
relative key                       what travels on it
=================================  ===========================================================
``data/<service>/<port>``          inline frames (bytes, or Zenoh SHM buffers between local processes)
``lane/<service>/<port>``          descriptors of frames in the runtime's zero-copy lane
``view/<service>/<port>``          decimated outputs for viewers (not part of lockstep)
``progress/<service>``             {service, k} after each step: credits of remote consumers
``stamps/<process>``               {process, k0, t: [wall s]} every 0.1 s: launchers' progress and timing
``setup/<process>``                set-up heartbeats {process, seq, phase, period_s}
``event/<process>``                {type: error | final | done, ...}
``ctlstate/<process>``             {held, hold_at, iteration} when a process's hold state changes
``status``                         the run's status, pushed by the launcher while clients follow it
``stop``                           a request to stop the run
``ctl/<service>``                  control queryable of a service
``ctl/_run/<process>``             control queryable of a process (pause, hold, resume, stop)
``ctl/_status``                    the run's status queryable
``ready/<process>/<zenoh id>``     liveliness: declared its subscribers, ready to start
``alive/<process>``                liveliness: the participant is on the bus
=================================  ===========================================================

``ANY`` in place of a name matches every name (a Zenoh ``*``); :func:`views` and the wildcard forms
are for subscribers and queries.
"""

from __future__ import annotations

ROOT = "aosim"
ANY = "*"


def run_root(run_id: str) -> str:
    """``aosim/<run_id>``: the root of every key of the run."""
    return f"{ROOT}/{run_id}"


def under(run_id: str, relative: str) -> str:
    """The absolute key of ``relative`` (one of the functions below) in run ``run_id``."""
    return f"{ROOT}/{run_id}/{relative}"


def relative_to(run_id: str, absolute: str, prefix: str = "") -> str:
    """``absolute`` without ``aosim/<run_id>/`` and then ``prefix`` (e.g. ``ctl_prefix()``)."""
    return str(absolute).removeprefix(f"{ROOT}/{run_id}/").removeprefix(prefix)


def data(service: str, port: str) -> str:
    return f"data/{service}/{port}"


def lane(service: str, port: str) -> str:
    return f"lane/{service}/{port}"


def view(service: str, port: str) -> str:
    return f"view/{service}/{port}"


def views() -> str:
    """Every view key of the run (a subscriber's key expression)."""
    return "view/**"


def view_prefix() -> str:
    return "view/"


def progress(service: str) -> str:
    return f"progress/{service}"


def stamps(process: str) -> str:
    return f"stamps/{process}"


def setup(process: str) -> str:
    return f"setup/{process}"


def event(process: str) -> str:
    return f"event/{process}"


def ctlstate(process: str) -> str:
    return f"ctlstate/{process}"


def status() -> str:
    return "status"


def stop() -> str:
    return "stop"


def ctl_prefix() -> str:
    return "ctl/"


def ctl(target: str) -> str:
    """Control queryable ``target``: a service, ``_run/<process>`` (:func:`ctl_run`), ``_status``."""
    return f"ctl/{target}"


STATUS_TARGET = "_status"  # the control target answering the run's status


def run_target(process: str) -> str:
    """The control target of a process (``ANY``: every process)."""
    return f"_run/{process}"


def ctl_run(process: str) -> str:
    return ctl(run_target(process))


def ctl_status() -> str:
    return ctl(STATUS_TARGET)


def ready(process: str, zid: str) -> str:
    return f"ready/{process}/{zid}"


def alive(process: str) -> str:
    return f"alive/{process}"


def last_part(key: str) -> str:
    """The last part of a key (a participant's name in ``alive/<process>``)."""
    return str(key).rsplit("/", 1)[-1]


def ready_parts(key: str) -> tuple[str, str]:
    """(process, zenoh id) of a ``ready/<process>/<zid>`` key."""
    name, zid = str(key).rsplit("/", 2)[-2:]
    return name, zid
