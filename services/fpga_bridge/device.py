"""Emulated FPGA centroiding device: its own process, speaking PROTOCOL.md version 1.

    python -m services.fpga_bridge.device --socket PATH      (Unix domain socket)
    python -m services.fpga_bridge.device --port N          (TCP on 127.0.0.1; 0 = any, printed)

Serves one connection, then exits (also on EOF: the bridge's death never leaves it running).
Prints ``READY <address>`` on stdout once listening.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys

from . import fixedpoint as fx
from . import protocol as pr

DEVICE_NAME = "aosim-emulated-fpga"
CAPABILITIES = {
    "inputs": ["images_f32"],  # spot images (photons / e⁻) only; phase input is not accepted
    "centroiders": ["cog", "tcog"],
    "max_pixel_bits": fx.MAX_PIXEL_BITS,
    "max_acc_bits": fx.MAX_ACC_BITS,
    "max_out_bits": fx.MAX_OUT_BITS,
    "max_frac_bits": fx.MAX_FRAC_BITS,
    "max_P": fx.MAX_P,
    "max_n_valid": 65535,
    "reference_subtraction": "device",
}


def error(seq, code, message):
    """Build an ERROR message (PROTOCOL.md §3).

    Parameters
    ----------
    seq : int
        Sequence number of the request it answers.
    code : str
        Error code: "VERSION", "STATE", "CONFIG", "FRAME", "TYPE".
    message : str
        Human-readable reason.

    Returns
    -------
    dict
        The ERROR message map.
    """
    return {"type": "ERROR", "seq": seq, "code": code, "message": message}


class Refusal(Exception):
    """A request the device refuses: answered as ERROR ``code`` with the message; the session goes on.

    Parameters
    ----------
    code : str
        ERROR code of the reply, e.g. "CONFIG" or "FRAME".
    message : str
        The reason, sent as the ERROR's message.
    """

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


def run_session(conn: socket.socket, versions, hello: dict, configure, frame) -> None:
    """Run the message loop every device program shares (PROTOCOL.md §3).

    HELLO and version negotiation, state checks, STATUS, BYE and unknown types are handled here;
    CONFIGURE and FRAME go to the device's handlers. Returns at BYE, at the end of the connection,
    or after a failed version negotiation.

    Parameters
    ----------
    conn : socket.socket
        The accepted connection.
    versions : sequence of int
        Protocol versions this device speaks; the highest common one is chosen.
    hello : dict
        The device's HELLO fields (``device``, ``capabilities``).
    configure : callable
        ``configure(msg) -> dict``: handles CONFIGURE, returns extra STATUS fields.
    frame : callable
        ``frame(msg) -> dict``: handles FRAME, returns the SLOPES fields.

    Notes
    -----
    Either handler may raise :class:`Refusal` (answered as ERROR with its code), or KeyError,
    ValueError, TypeError or ProtocolError (answered as ERROR CONFIG or FRAME); the session goes on.
    """
    version, configured, frames = None, False, 0
    while True:
        try:
            msg = pr.recv(conn)
        except pr.ProtocolError:
            return
        t, seq = msg["type"], msg["seq"]
        if t == "HELLO":
            common = sorted(set(int(v) for v in msg.get("versions", [])) & set(versions))
            if not common:
                pr.send(
                    conn,
                    error(
                        seq,
                        "VERSION",
                        f"no common protocol version: client offers "
                        f"{msg.get('versions')}, device supports {list(versions)}",
                    ),
                )
                return
            version = common[-1]
            pr.send(conn, {"type": "HELLO", "seq": seq, "version": version, "pid": os.getpid(), **hello})
        elif version is None:
            pr.send(conn, error(seq, "STATE", f"{t} before HELLO"))
        elif t in ("CONFIGURE", "FRAME"):
            if t == "FRAME" and not configured:
                pr.send(conn, error(seq, "STATE", "FRAME before CONFIGURE"))
                continue
            try:
                fields = configure(msg) if t == "CONFIGURE" else frame(msg)
            except Refusal as e:
                pr.send(conn, error(seq, e.code, str(e)))
                continue
            except (KeyError, ValueError, TypeError, pr.ProtocolError) as e:
                pr.send(conn, error(seq, "CONFIG" if t == "CONFIGURE" else "FRAME", str(e)))
                continue
            if t == "CONFIGURE":
                configured = True
                pr.send(conn, {"type": "STATUS", "seq": seq, "state": "configured", "frames": frames, **fields})
            else:
                frames += 1
                pr.send(conn, {"type": "SLOPES", "seq": seq, **fields})
        elif t == "STATUS":
            pr.send(
                conn, {"type": "STATUS", "seq": seq, "state": "configured" if configured else "idle", "frames": frames}
            )
        elif t == "BYE":
            pr.send(conn, {"type": "STATUS", "seq": seq, "state": "closed", "frames": frames})
            return
        else:
            pr.send(conn, error(seq, "TYPE", f"unknown message type {t!r}"))


def serve(conn: socket.socket, argv_versions=pr.SUPPORTED_VERSIONS) -> None:
    """Serve one connection as the emulated fixed-point device (PROTOCOL.md §3–§4).

    Parameters
    ----------
    conn : socket.socket
        The accepted connection.
    argv_versions : sequence of int, default ``protocol.SUPPORTED_VERSIONS``
        Protocol versions this device speaks (the ``--versions`` option).
    """
    state: dict[str, fx.Design | None] = {"design": None}

    def configure(msg):
        ref = msg.get("reference_q")
        d = fx.Design(
            n_valid=int(msg["n_valid"]),
            P=int(msg["P"]),
            pixel_bits=int(msg["pixel_bits"]),
            pixel_gain=float(msg["pixel_gain"]),
            acc_bits=int(msg["acc_bits"]),
            frac_bits=int(msg["frac_bits"]),
            out_bits=int(msg["out_bits"]),
            centroider=str(msg.get("centroider", "cog")),
            threshold_q16=int(msg.get("threshold_q16", 0)),
            reference_q=None if ref is None else pr.unpack_array(ref, "int64"),
        )
        d.check()
        state["design"] = d
        return {"lsb_px": 2.0**-d.frac_bits}

    def frame(msg):
        design = state["design"]
        if design is None:  # run_session passes a FRAME on only after a CONFIGURE succeeded
            raise Refusal("STATE", "FRAME before CONFIGURE")
        img = pr.unpack_array(msg["images"], "float32")
        if img.shape != (design.n_valid, design.P, design.P):
            raise ValueError(f"images shape {img.shape}, configured ({design.n_valid}, {design.P}, {design.P})")
        words, flags, diag = fx.pipeline(img, design)
        return {"slopes": pr.pack_array(words, "int32"), "lsb_px": 2.0**-design.frac_bits, "flags": int(flags), **diag}

    run_session(conn, argv_versions, {"device": DEVICE_NAME, "capabilities": CAPABILITIES}, configure, frame)


def main(argv=None) -> int:
    """Run the emulated device program (command line in the module docstring).

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments; None: ``sys.argv[1:]``.

    Returns
    -------
    int
        Exit status, 0.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--socket", help="Unix domain socket path")
    g.add_argument("--port", type=int, help="TCP port on 127.0.0.1 (0: any)")
    ap.add_argument(
        "--versions",
        default=",".join(map(str, pr.SUPPORTED_VERSIONS)),
        help="protocol versions this device speaks (tests use it to provoke a mismatch)",
    )
    a = ap.parse_args(argv)
    versions = tuple(int(v) for v in a.versions.split(","))
    return listen(a.socket, a.port, lambda conn: serve(conn, versions))


def listen(socket_path: str | None, port: int | None, serve_one) -> int:
    """Listen, print ``READY <address>``, serve exactly one connection, then clean up.

    Parameters
    ----------
    socket_path : str or None
        Unix domain socket path (an existing file there is replaced); None or empty: TCP.
    port : int or None
        TCP port on 127.0.0.1 when ``socket_path`` is not given (0: any free port, printed).
    serve_one : callable
        ``serve_one(conn)``: serves the accepted connection.

    Returns
    -------
    int
        The exit status, 0.
    """
    if socket_path:
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        if os.path.exists(socket_path):
            os.unlink(socket_path)
        srv.bind(socket_path)
        addr = socket_path
    else:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.bind(("127.0.0.1", port))
        addr = f"127.0.0.1:{srv.getsockname()[1]}"
    srv.listen(1)
    print(f"READY {addr}", flush=True)
    conn, _ = srv.accept()
    srv.close()
    try:
        serve_one(conn)
    finally:
        conn.close()
        if socket_path and os.path.exists(socket_path):
            os.unlink(socket_path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
