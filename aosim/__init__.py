"""aosim: end-to-end adaptive optics simulation as services on a Zenoh bus."""

from aosim.stage import In, Out, Output, PortSpec, Stage

__version__ = "0.1.0"
__all__ = ["In", "Out", "Output", "PortSpec", "Stage", "connect"]


def connect(run: str, endpoints=None, timeout_s: float = 10.0):
    """Attach to a running simulation: see :mod:`aosim.client`."""
    from aosim.client import connect as _connect
    return _connect(run, endpoints, timeout_s)
