"""aosim: end-to-end adaptive optics simulation as services on a Zenoh bus.

In Python: :func:`load` a manifest (a shipped name or a path), edit it, :func:`simulate` it in this
process, list a stage's parameters with :func:`params`; :func:`connect` attaches to a running run
(docs/python-api.md).

The public stage contract is :mod:`aosim.stage` (``aosim.Stage``, ``aosim.In``, ``aosim.Out``,
``aosim.Output``, ``aosim.PortSpec``), the port contracts :mod:`aosim.ports`, the shared physics
:mod:`aosim.optics`.
"""

__version__ = "0.1.0"
__all__ = ["In", "Out", "Output", "PortSpec", "ShardInfo", "Stage", "connect", "load", "params", "simulate"]

_STAGE_NAMES = {"In", "Out", "Output", "PortSpec", "ShardInfo", "Stage"}


def __getattr__(name: str):
    # loaded on first use, not at ``import aosim``: the native libraries (zenoh, numpy's BLAS) must
    # load in the order they always have, which float32 results of some runs depend on to the last bit
    if name in _STAGE_NAMES:
        from aosim import stage

        return getattr(stage, name)
    raise AttributeError(f"module 'aosim' has no attribute {name!r}")


def connect(run: str, endpoints=None, timeout_s: float = 10.0, credential: str | None = None):
    """Attach to a running simulation: see :mod:`aosim.control.client`."""
    from aosim.control.client import connect as _connect

    return _connect(run, endpoints, timeout_s, credential)


def load(manifest):
    """An editable manifest: a shipped manifest's name (``"scao-8m"``, see ``aosim list``) or a path.

    Returns a :class:`aosim.compose.document.ManifestDocument`: sections and services by attribute
    or key (``m.services.atmos.params.r0_m = 0.12``), ``m.set("atmos.r0_m", 0.12)`` by the paths of
    ``--set``; validated by ``m.check()`` and when simulated."""
    from aosim.compose.document import ManifestDocument

    return ManifestDocument.load(manifest)


def simulate(manifest, iterations=None, set=None, seed=None, out_dir=None, progress=False, run_id=None):
    """Run a manifest in this process, as ``aosim up --single-process`` (same bits); returns a
    :class:`aosim.runtime.simulate.Result` (``summary``, ``psf``, ``strehl_series``, ...). See
    :func:`aosim.runtime.simulate.simulate` for the parameters."""
    _one_blas_thread()
    from aosim.runtime.simulate import simulate as _simulate

    return _simulate(
        manifest, iterations=iterations, set=set, seed=seed, out_dir=out_dir, progress=progress, run_id=run_id
    )


def params(impl):
    """The parameters of a stage (``"services.wfs:ShackHartmannWFS"`` or a Stage class): name, type,
    units, default, range and doc of each, offline; a list of ParamInfo printed as a table."""
    from aosim.compose.param_docs import stage_params

    return stage_params(impl)


def _one_blas_thread() -> None:
    # as the command line does (cli.main): one BLAS thread, set before numpy loads, so results are
    # those of `aosim up`; a process that loaded numpy already keeps the threads it has
    import os
    import sys

    if "numpy" not in sys.modules:
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
