"""Wire format of the aosim FPGA device protocol (PROTOCOL.md §1): length-prefixed msgpack maps."""

from __future__ import annotations

import socket
import struct

import msgpack
import numpy as np

VERSION = 1
SUPPORTED_VERSIONS = (1,)
MAX_MESSAGE = 256 * 1024 * 1024
_LEN = struct.Struct(">I")


class ProtocolError(Exception):
    """Malformed message, or the peer closed the connection."""


def send(sock: socket.socket, msg: dict) -> None:
    body = msgpack.packb(msg, use_bin_type=True)
    sock.sendall(_LEN.pack(len(body)) + body)


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ProtocolError("connection closed by peer")
        buf += chunk
    return bytes(buf)


def recv(sock: socket.socket) -> dict:
    (n,) = _LEN.unpack(_recv_exact(sock, 4))
    if n > MAX_MESSAGE:
        raise ProtocolError(f"message of {n} bytes exceeds the {MAX_MESSAGE}-byte limit")
    msg = msgpack.unpackb(_recv_exact(sock, n), raw=False)
    if not isinstance(msg, dict) or "type" not in msg or "seq" not in msg:
        raise ProtocolError("message is not a map with 'type' and 'seq'")
    return msg


def pack_array(a: np.ndarray, dtype: str) -> dict:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<"))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(d: dict, dtype: str | None = None) -> np.ndarray:
    if dtype is not None and d["dtype"] != dtype:
        raise ProtocolError(f"array dtype {d['dtype']!r}, expected {dtype!r}")
    dt = np.dtype(d["dtype"]).newbyteorder("<")
    a = np.frombuffer(d["data"], dtype=dt)
    shape = tuple(int(s) for s in d["shape"])
    if a.size != int(np.prod(shape)):
        raise ProtocolError(f"array of {a.size} elements does not match shape {shape}")
    return a.reshape(shape).astype(dt.newbyteorder("="), copy=False)
