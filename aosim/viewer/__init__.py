"""Live viewers of a running simulation.

``aosim view RUN`` subscribes to the run's ``view/**`` keys as its own Zenoh peer and logs what it
receives to Rerun (:func:`aosim.viewer.rerun_bridge.run_viewer`). Rerun (``rerun-sdk``, the ``viewer``
extra) is imported only when a viewer starts, so the rest of aosim never needs it.
"""

from __future__ import annotations


def run_viewer(*args, **kwargs) -> int:
    """Run a viewer: :func:`aosim.viewer.rerun_bridge.run_viewer`, imported when called.

    Parameters
    ----------
    *args, **kwargs
        The arguments of :func:`aosim.viewer.rerun_bridge.run_viewer`.

    Returns
    -------
    int
        0 after a clean stop.
    """
    from aosim.viewer.rerun_bridge import run_viewer as _run_viewer

    return _run_viewer(*args, **kwargs)


__all__ = ["run_viewer"]
