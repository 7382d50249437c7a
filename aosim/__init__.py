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
    """Attach to a running simulation: see :mod:`aosim.control.client`.

    Parameters
    ----------
    run : str
        The run's name or run id (this host), or its run id when ``endpoints`` is given.
    endpoints : list of str, optional
        Zenoh endpoints of the run; by default found from the runs registered on this host.
    timeout_s : float, default 10.0
        How long to wait for the run (s): to connect, and for each request.
    credential : str, optional
        The run's credential file (default: the one the run registered on this host, else
        ``$AOSIM_CREDENTIAL``).

    Returns
    -------
    aosim.control.client.Simulation
        A handle on the running simulation.
    """
    from aosim.control.client import connect as _connect

    return _connect(run, endpoints, timeout_s, credential)


def load(manifest):
    """Load an editable manifest.

    Parameters
    ----------
    manifest : str or Path
        A shipped manifest's name (``"scao-8m"``, see ``aosim list``) or a path.

    Returns
    -------
    aosim.compose.document.ManifestDocument
        Sections and services by attribute or key (``m.services.atmos.params.r0_m = 0.12``),
        ``m.set("atmos.r0_m", 0.12)`` by the paths of ``--set``; validated by ``m.check()`` and
        when simulated.
    """
    from aosim.compose.document import ManifestDocument

    return ManifestDocument.load(manifest)


def simulate(manifest, iterations=None, set=None, seed=None, out_dir=None, progress=False, run_id=None):
    """Run a manifest in this process, as ``aosim up --single-process`` (same bits).

    See :func:`aosim.runtime.simulate.simulate` for the parameters in full.

    Parameters
    ----------
    manifest : ManifestDocument, str or Path
        An editable manifest (:func:`load`), a manifest file or a shipped manifest's name.
    iterations : int, optional
        Loop iterations (``run.iterations``); calibration iterations come on top.
    set : dict, optional
        ``{dotted path: value}``, the paths of ``--set``, with Python values.
    seed : int, optional
        ``run.seed``.
    out_dir : str or Path, optional
        Where to write the run's files; by default a temporary folder.
    progress : bool, default False
        Show the progress line (on stderr).
    run_id : str, optional
        Bus name of the run (default ``run.name`` plus a random suffix).

    Returns
    -------
    aosim.runtime.simulate.Result
        ``summary``, ``psf``, ``strehl_series``, ...
    """
    _one_blas_thread()
    from aosim.runtime.simulate import simulate as _simulate

    return _simulate(
        manifest, iterations=iterations, set=set, seed=seed, out_dir=out_dir, progress=progress, run_id=run_id
    )


def params(impl):
    """List the parameters of a stage, offline.

    Parameters
    ----------
    impl : str or type
        An ``impl`` string (``"services.wfs:ShackHartmannWFS"``) or a Stage class.

    Returns
    -------
    aosim.compose.param_docs.ParamList
        A list of ParamInfo (name, type, units, default, range and doc of each), printed as a
        table.
    """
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
