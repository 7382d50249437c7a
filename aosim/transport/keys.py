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
    """Return ``aosim/<run_id>``: the root of every key of the run.

    Parameters
    ----------
    run_id : str
        The run's bus name.

    Returns
    -------
    str
        The run's root key.
    """
    return f"{ROOT}/{run_id}"


def under(run_id: str, relative: str) -> str:
    """Return the absolute key of ``relative`` (one of the functions below) in run ``run_id``.

    Parameters
    ----------
    run_id : str
        The run's bus name.
    relative : str
        A key (or key expression) relative to the run's root.

    Returns
    -------
    str
        ``aosim/<run_id>/<relative>``.
    """
    return f"{ROOT}/{run_id}/{relative}"


def relative_to(run_id: str, absolute: str, prefix: str = "") -> str:
    """Return ``absolute`` without ``aosim/<run_id>/`` and then ``prefix``.

    Parameters
    ----------
    run_id : str
        The run's bus name.
    absolute : str
        An absolute key (a Zenoh key expression is taken as its text).
    prefix : str, optional
        Also removed after the run's root (e.g. ``ctl_prefix()``); default "".

    Returns
    -------
    str
        The key relative to the run (and to ``prefix``); unchanged where a prefix does not match.
    """
    return str(absolute).removeprefix(f"{ROOT}/{run_id}/").removeprefix(prefix)


def data(service: str, port: str) -> str:
    """Return the key of inline frames of an output.

    Parameters
    ----------
    service : str
        The service's name.
    port : str
        Its output port.

    Returns
    -------
    str
        ``data/<service>/<port>``.
    """
    return f"data/{service}/{port}"


def lane(service: str, port: str) -> str:
    """Return the key of an output's zero-copy lane descriptors.

    Parameters
    ----------
    service : str
        The service's name.
    port : str
        Its output port.

    Returns
    -------
    str
        ``lane/<service>/<port>``.
    """
    return f"lane/{service}/{port}"


def view(service: str, port: str) -> str:
    """Return the key of an output's decimated frames for viewers.

    Parameters
    ----------
    service : str
        The service's name.
    port : str
        Its output port.

    Returns
    -------
    str
        ``view/<service>/<port>``.
    """
    return f"view/{service}/{port}"


def views() -> str:
    """Return every view key of the run (a subscriber's key expression).

    Returns
    -------
    str
        ``view/**``.
    """
    return "view/**"


def view_prefix() -> str:
    """Return the prefix of every view key.

    Returns
    -------
    str
        ``view/``.
    """
    return "view/"


def progress(service: str) -> str:
    """Return the key of a service's progress (credits of remote consumers).

    Parameters
    ----------
    service : str
        The service's name.

    Returns
    -------
    str
        ``progress/<service>``.
    """
    return f"progress/{service}"


def stamps(process: str) -> str:
    """Return the key of a process's progress and timing stamps.

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).

    Returns
    -------
    str
        ``stamps/<process>``.
    """
    return f"stamps/{process}"


def setup(process: str) -> str:
    """Return the key of a process's set-up heartbeats.

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).

    Returns
    -------
    str
        ``setup/<process>``.
    """
    return f"setup/{process}"


def event(process: str) -> str:
    """Return the key of a process's events (error, final, done).

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).

    Returns
    -------
    str
        ``event/<process>``.
    """
    return f"event/{process}"


def ctlstate(process: str) -> str:
    """Return the key of a process's hold state.

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).

    Returns
    -------
    str
        ``ctlstate/<process>``.
    """
    return f"ctlstate/{process}"


def status() -> str:
    """Return the key of the run's status, pushed by the launcher.

    Returns
    -------
    str
        ``status``.
    """
    return "status"


def stop() -> str:
    """Return the key of requests to stop the run.

    Returns
    -------
    str
        ``stop``.
    """
    return "stop"


def ctl_prefix() -> str:
    """Return the prefix of every control key.

    Returns
    -------
    str
        ``ctl/``.
    """
    return "ctl/"


def ctl(target: str) -> str:
    """Return the key of control queryable ``target``.

    Parameters
    ----------
    target : str
        A service, ``_run/<process>`` (:func:`ctl_run`) or ``_status``.

    Returns
    -------
    str
        ``ctl/<target>``.
    """
    return f"ctl/{target}"


STATUS_TARGET = "_status"  # the control target answering the run's status


def run_target(process: str) -> str:
    """Return the control target of a process (``ANY``: every process).

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).

    Returns
    -------
    str
        ``_run/<process>``.
    """
    return f"_run/{process}"


def ctl_run(process: str) -> str:
    """Return the key of a process's control queryable (pause, hold, resume, stop).

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).

    Returns
    -------
    str
        ``ctl/_run/<process>``.
    """
    return ctl(run_target(process))


def ctl_status() -> str:
    """Return the key of the run's status queryable.

    Returns
    -------
    str
        ``ctl/_status``.
    """
    return ctl(STATUS_TARGET)


def ready(process: str, zid: str) -> str:
    """Return the liveliness key of a participant ready to start.

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).
    zid : str
        Its Zenoh session id.

    Returns
    -------
    str
        ``ready/<process>/<zid>``.
    """
    return f"ready/{process}/{zid}"


def alive(process: str) -> str:
    """Return the liveliness key of a participant on the bus.

    Parameters
    ----------
    process : str
        The process group's name (``ANY``: every process).

    Returns
    -------
    str
        ``alive/<process>``.
    """
    return f"alive/{process}"


def last_part(key: str) -> str:
    """Return the last part of a key (a participant's name in ``alive/<process>``).

    Parameters
    ----------
    key : str
        A key (a Zenoh key expression is taken as its text).

    Returns
    -------
    str
        The text after the last ``/``.
    """
    return str(key).rsplit("/", 1)[-1]


def ready_parts(key: str) -> tuple[str, str]:
    """Return the process and Zenoh id of a ``ready/<process>/<zid>`` key.

    Parameters
    ----------
    key : str
        A ready key, relative or absolute.

    Returns
    -------
    tuple of (str, str)
        ``(process, zenoh id)``.
    """
    name, zid = str(key).rsplit("/", 2)[-2:]
    return name, zid
