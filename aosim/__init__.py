"""aosim: end-to-end adaptive optics simulation as services on a Zenoh bus.

The public stage contract is :mod:`aosim.stage` (``aosim.Stage``, ``aosim.In``, ``aosim.Out``,
``aosim.Output``, ``aosim.PortSpec``), the port contracts :mod:`aosim.ports`, the shared physics
:mod:`aosim.optics`.
"""

__version__ = "0.1.0"
__all__ = ["In", "Out", "Output", "PortSpec", "ShardInfo", "Stage", "connect"]

_STAGE_NAMES = {"In", "Out", "Output", "PortSpec", "ShardInfo", "Stage"}


def __getattr__(name: str):
    # loaded on first use, not at ``import aosim``: the native libraries (zenoh, numpy's BLAS) must
    # load in the order they always have, which float32 results of some runs depend on to the last bit
    if name in _STAGE_NAMES:
        from aosim import stage
        return getattr(stage, name)
    raise AttributeError(f"module 'aosim' has no attribute {name!r}")


def connect(run: str, endpoints=None, timeout_s: float = 10.0):
    """Attach to a running simulation: see :mod:`aosim.control.client`."""
    from aosim.control.client import connect as _connect
    return _connect(run, endpoints, timeout_s)
