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
    """Send one message: a 4-byte big-endian length, then the msgpack-encoded map.

    Parameters
    ----------
    sock : socket.socket
        Connected stream socket (Unix domain or TCP).
    msg : dict
        The message map (``type``, ``seq`` and the type's fields; arrays as :func:`pack_array` maps).
    """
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
    """Receive one length-prefixed msgpack message.

    Parameters
    ----------
    sock : socket.socket
        Connected stream socket; blocks until a whole message has arrived (or the socket times out).

    Returns
    -------
    dict
        The decoded map; it has ``type`` and ``seq``.

    Raises
    ------
    ProtocolError
        The peer closed the connection, the message exceeds ``MAX_MESSAGE`` bytes, or it is not a
        map with ``type`` and ``seq``.
    """
    (n,) = _LEN.unpack(_recv_exact(sock, 4))
    if n > MAX_MESSAGE:
        raise ProtocolError(f"message of {n} bytes exceeds the {MAX_MESSAGE}-byte limit")
    msg = msgpack.unpackb(_recv_exact(sock, n), raw=False)
    if not isinstance(msg, dict) or "type" not in msg or "seq" not in msg:
        raise ProtocolError("message is not a map with 'type' and 'seq'")
    return msg


def pack_array(a: np.ndarray, dtype: str) -> dict:
    """Encode an array as the protocol's array map (little-endian, C order).

    Parameters
    ----------
    a : ndarray
        Array of any shape; converted to ``dtype``.
    dtype : str
        NumPy dtype name of the wire data, e.g. ``"float32"``, ``"int32"``, ``"int64"``.

    Returns
    -------
    dict
        ``{"dtype": dtype, "shape": list of int, "data": bytes}``.
    """
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<"))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(d: dict, dtype: str | None = None) -> np.ndarray:
    """Decode an array map made by :func:`pack_array`.

    Parameters
    ----------
    d : dict
        Array map with ``dtype``, ``shape`` and ``data`` (little-endian bytes).
    dtype : str, optional
        Expected dtype name; None accepts any.

    Returns
    -------
    ndarray
        Array of shape ``d["shape"]`` in native byte order (read-only when no conversion was needed).

    Raises
    ------
    ProtocolError
        The dtype is not ``dtype``, or the data's size does not match the shape.
    """
    if dtype is not None and d["dtype"] != dtype:
        raise ProtocolError(f"array dtype {d['dtype']!r}, expected {dtype!r}")
    dt = np.dtype(d["dtype"]).newbyteorder("<")
    a = np.frombuffer(d["data"], dtype=dt)
    shape = tuple(int(s) for s in d["shape"])
    if a.size != int(np.prod(shape)):
        raise ProtocolError(f"array of {a.size} elements does not match shape {shape}")
    return a.reshape(shape).astype(dt.newbyteorder("="), copy=False)
