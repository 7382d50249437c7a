"""GPU wavefront-sensing device: its own process, speaking PROTOCOL.md version 1 (§6, phase input).

    python -m services.fpga_bridge.gpu_device --socket PATH [--backend cupy|numpy]
    python -m services.fpga_bridge.gpu_device --port N      [--backend cupy|numpy]

Takes pupil OPD frames, makes the Shack-Hartmann spot images (batched FFTs, exact pixel
integration, detector noise) and centroids them on the GPU with CuPy (``--backend cupy``, the
default), in float32 (services.fpga_bridge.phase_pipeline). ``--backend numpy`` runs the same
program on the CPU (the "array-cpu" device: tests and machines without a GPU). With the cupy
backend and no usable GPU the process exits with status 3 and the reason on stderr before it
prints READY, so the bridge reports it instead of waiting.

Serves one connection, then exits (also on EOF). Prints ``READY <address>`` once listening.
"""

from __future__ import annotations

import argparse
import importlib
import socket
import sys

import numpy as np

from . import protocol as pr
from .device import Refusal, listen, run_session
from .phase_pipeline import OPTIONAL_ARRAYS, TABLE_ARRAYS, PhasePipeline, gpu_available


def capabilities(backend: str, description: str) -> dict:
    """Return the ``capabilities`` field of this device's HELLO (PROTOCOL.md §6).

    Parameters
    ----------
    backend : str
        "cupy" or "numpy".
    description : str
        What the accelerator is (GPU name, or the CPU note).

    Returns
    -------
    dict
        Inputs, centroiders, arithmetic, noise terms, where the reference is subtracted, backend
        and accelerator.
    """
    return {
        "inputs": ["phase_f32"],
        "centroiders": ["cog", "tcog", "wcog"],
        "arithmetic": "float32",
        "noise": ["photon", "read", "background", "dark", "adc"],
        "reference_subtraction": "host",
        "backend": backend,
        "accelerator": description,
    }


def _tables(msg: dict) -> dict:
    t = {k: v for k, v in msg.items() if k not in ("type", "seq", "seed", *TABLE_ARRAYS, *OPTIONAL_ARRAYS)}
    for name in TABLE_ARRAYS:
        if name not in msg:
            raise KeyError(f"CONFIGURE: missing table {name!r}")
        t[name] = pr.unpack_array(msg[name])
    for name in OPTIONAL_ARRAYS:
        if msg.get(name) is not None:
            t[name] = pr.unpack_array(msg[name])
    return t


def warm_up(pipeline: PhasePipeline, xp) -> None:
    """Run one frame with and one without noise, so kernel compilation happens during CONFIGURE.

    The noise comes from a throw-away generator (the pipeline's own stream is untouched), so
    kernel compilation and FFT plans happen during CONFIGURE, not in the loop's first FRAME.

    Parameters
    ----------
    pipeline : PhasePipeline
        The newly configured pipeline.
    xp : module
        Its array module (``cupy`` or ``numpy``).
    """
    own = pipeline.random
    pipeline.random = xp.random.RandomState(0)
    try:
        zeros = xp.zeros((pipeline.n, pipeline.n), dtype=xp.float32)
        for noise in (False, True):
            pipeline.frame(zeros, 1.0, noise)
    finally:
        pipeline.random = own


def serve(conn: socket.socket, xp, backend: str, description: str) -> None:
    """Serve one connection as the phase-input device (PROTOCOL.md §6).

    Parameters
    ----------
    conn : socket.socket
        The accepted connection.
    xp : module
        Array module the pipeline runs on (``cupy`` or ``numpy``).
    backend : str
        "cupy" or "numpy" (reported in HELLO).
    description : str
        What the accelerator is (reported in HELLO).
    """
    state: dict[str, PhasePipeline | None] = {"pipeline": None}

    def configure(msg):
        if msg.get("input") != "phase_f32":
            raise Refusal("CONFIG", f"input {msg.get('input')!r}: this device takes 'phase_f32'")
        seed = int(msg.get("seed", 0))
        old = state["pipeline"]
        try:
            new = PhasePipeline(xp, _tables(msg), seed)
            warm_up(new, xp)
        except (KeyError, ValueError, TypeError, pr.ProtocolError):
            raise  # a bad request: ERROR CONFIG with its message
        except Exception as e:  # the accelerator failed (out of memory, a CUDA library): say so
            raise Refusal("CONFIG", f"device failure: {type(e).__name__}: {e}") from None
        if old is not None and old.seed == seed:
            new.random = old.random  # a reconfiguration continues the noise stream
        state["pipeline"] = new
        return {}

    def frame(msg):
        pipeline = state["pipeline"]
        if pipeline is None:  # run_session passes a FRAME on only after a CONFIGURE succeeded
            raise Refusal("STATE", "FRAME before CONFIGURE")
        opd = pr.unpack_array(msg["opd"], "float32")
        if opd.shape != (pipeline.n, pipeline.n):
            raise ValueError(f"opd shape {opd.shape}, configured ({pipeline.n}, {pipeline.n})")
        if not np.isfinite(opd).all():
            raise ValueError("opd has non-finite values")  # CuPy's Poisson would give 0, not fail
        flux = float(msg["flux"])
        if not np.isfinite(flux) or flux < 0:
            raise ValueError(f"flux {flux}: expected a finite value ≥ 0")
        try:
            cents, images = pipeline.frame(opd, flux, bool(msg.get("noise", False)))
        except Exception as e:  # a device failure answers ERROR; the bridge stops the loop by name
            raise Refusal("FRAME", f"device failure: {type(e).__name__}: {e}") from None
        reply = {"centroids": pr.pack_array(_host(xp, cents), "float32")}
        if msg.get("want_images"):
            reply["images"] = pr.pack_array(_host(xp, images), "float32")
        return reply

    hello = {"device": f"aosim-gpu-wfs ({backend})", "capabilities": capabilities(backend, description)}
    run_session(conn, pr.SUPPORTED_VERSIONS, hello, configure, frame)


def _host(xp, a) -> np.ndarray:
    return a.get() if hasattr(a, "get") and xp is not np else np.asarray(a)


def main(argv=None) -> int:
    """Run the GPU device program (command line in the module docstring).

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments; None: ``sys.argv[1:]``.

    Returns
    -------
    int
        Exit status: 0, or 3 when the cupy backend finds no usable GPU (reason on stderr).
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--socket", help="Unix domain socket path")
    g.add_argument("--port", type=int, help="TCP port on 127.0.0.1 (0: any)")
    ap.add_argument("--backend", choices=("cupy", "numpy"), default="cupy")
    a = ap.parse_args(argv)
    if a.backend == "cupy":
        ok, description = gpu_available()
        if not ok:
            print(f"gpu device: no GPU: {description}", file=sys.stderr, flush=True)
            return 3
        xp = importlib.import_module("cupy")  # by name: the optional "gpu" extra, without type information
    else:
        xp, description = np, "CPU (NumPy; the GPU program without a GPU)"
    return listen(a.socket, a.port, lambda conn: serve(conn, xp, a.backend, description))


if __name__ == "__main__":
    sys.exit(main())
