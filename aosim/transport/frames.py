"""Frame codec: the one wire format every aosim service speaks on the bus.

A frame is one contiguous buffer::

    MAGIC (4 bytes, b"AOF1")
    header_len (uint32, little-endian)
    header (msgpack map, header_len bytes)
    zero padding, so that the payload starts at an offset that is a multiple of 64
    payload (exactly ``header.nbytes`` bytes, C order, little-endian; empty for lane frames)

The payload offset is therefore ``align64(8 + header_len)``, and a valid frame is
exactly ``payload_offset + inline_nbytes`` long, where ``inline_nbytes`` is
``header.nbytes`` for an inline frame and 0 for a lane frame (a frame whose array
lives in a shared-memory segment described by ``header.lane``).

The decoder trusts nothing in the buffer: every length is checked against the
buffer before it is used, msgpack decoding is bounded by the header length, and
every field is checked for type and range.  Any malformed input raises
:class:`~aosim.errors.FrameError` and nothing else.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass, field, fields
from typing import Any

import msgpack
import numpy as np

from aosim.errors import FrameError

__all__ = [
    "MAGIC",
    "SCHEMA_VERSION",
    "MAX_HEADER_BYTES",
    "MAX_PAYLOAD_BYTES",
    "MAX_NDIM",
    "MAX_META_DEPTH",
    "PAYLOAD_ALIGN",
    "DTYPES",
    "FrameHeader",
    "make_header",
    "frame_size",
    "encode_frame",
    "encode_frame_into",
    "decode_frame",
    "decode_header",
    "FrameError",
]

MAGIC = b"AOF1"
SCHEMA_VERSION = 1

#: Largest msgpack header accepted, in bytes (also bounds what msgpack may allocate).
MAX_HEADER_BYTES = 1 << 20
#: Largest array a frame may describe, in bytes (1 TiB: bigger is certainly hostile).
MAX_PAYLOAD_BYTES = 1 << 40
MAX_NDIM = 8
#: Deepest nesting of lists/dicts inside ``meta`` (a top-level meta value is depth 1).
MAX_META_DEPTH = 8
#: Payload offset alignment in bytes (cache line / AVX-512 width).
PAYLOAD_ALIGN = 64
#: Largest value a msgpack integer can carry; bigger ints cannot be encoded at all.
_MAX_UINT64 = (1 << 64) - 1

_PREFIX = struct.Struct("<4sI")  # MAGIC, header_len
_PREFIX_LEN = _PREFIX.size  # 8

#: Canonical dtype name -> little-endian numpy dtype.  Only plain numeric types:
#: object, string, datetime and structured dtypes cannot be viewed safely from bytes.
DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in (
        "bool",
        "uint8",
        "uint16",
        "uint32",
        "uint64",
        "int8",
        "int16",
        "int32",
        "int64",
        "float32",
        "float64",
        "complex64",
        "complex128",
    )
}

#: Segment names end up as shared-memory object names: a conservative charset, and
#: no leading "." so ".", ".." and hidden names are impossible.
_SEGMENT_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,254}")
_LANE_KEYS = ("segment", "slot", "seq", "offset", "nbytes")


def _align(n: int) -> int:
    """Round ``n`` (bytes) up to the next multiple of PAYLOAD_ALIGN."""
    return (n + PAYLOAD_ALIGN - 1) // PAYLOAD_ALIGN * PAYLOAD_ALIGN


def _brief(v: Any) -> str:
    """Return a short description of an untrusted value for error messages.

    Never reprs containers (a hostile, deeply nested one would hit RecursionError)
    nor huge ints (str() of a >4300-digit int raises ValueError).
    """
    t = type(v)
    if v is None or t is bool or t is float:
        return repr(v)
    if t is int:
        return repr(v) if v.bit_length() <= 128 else f"an int of {v.bit_length()} bits"
    if t is str or t is bytes:
        return repr(v[:60]) + ("..." if len(v) > 60 else "")
    try:
        n = len(v)
    except Exception:  # arbitrary user object: its __len__ may do anything
        return t.__name__
    return f"{t.__name__} of length {n}"


def _is_int(v: Any) -> bool:
    # bool is an int subclass in Python; it is never acceptable where a count is meant.
    return type(v) is int


def _check_uint(name: str, v: Any) -> int:
    """Check that ``v`` is a non-bool int in [0, 2**64 - 1] (what msgpack can carry)."""
    if not _is_int(v):
        raise FrameError(f"{name} must be an int, got {type(v).__name__} {_brief(v)}")
    if v < 0 or v > _MAX_UINT64:
        raise FrameError(f"{name} must be in [0, 2**64 - 1], got {_brief(v)}")
    return v


def _check_str(name: str, v: Any) -> str:
    if type(v) is not str:
        raise FrameError(f"{name} must be a str, got {type(v).__name__} {_brief(v)}")
    return v


def _check_meta_value(path: str, v: Any, depth: int) -> None:
    """Recursively check one meta value; ``depth`` is its container-nesting level.

    Recursion is bounded by MAX_META_DEPTH because we refuse to descend further.
    Exact type checks (not isinstance) so that what we accept is exactly what msgpack
    round-trips: tuples, numpy scalars, bytearrays etc. would come back as something else.
    """
    t = type(v)
    if v is None or t is bool or t is float or t is str or t is bytes:
        return
    if t is int:
        # msgpack carries int64 and uint64 only.
        if not -(1 << 63) <= v <= _MAX_UINT64:
            raise FrameError(f"meta{path} = {_brief(v)} does not fit in 64 bits")
        return
    if t is list or t is dict:
        if depth > MAX_META_DEPTH:
            raise FrameError(f"meta{path} is nested deeper than {MAX_META_DEPTH} levels")
        if t is list:
            for i, item in enumerate(v):
                # long lists of plain numbers (a batch's iterations and times) are checked inline;
                # containers, big ints and bad items take the full path, which names the item
                ti = type(item)
                if (
                    ti is float
                    or ti is str
                    or ti is bool
                    or ti is bytes
                    or item is None
                    or (ti is int and -(1 << 63) <= item <= _MAX_UINT64)
                ):
                    continue
                _check_meta_value(f"{path}[{i}]", item, depth + 1)
        else:
            for k, item in v.items():
                if type(k) is not str:
                    raise FrameError(f"meta{path} has a non-str key {_brief(k)}")
                _check_meta_value(f"{path}[{_brief(k)}]", item, depth + 1)
        return
    raise FrameError(
        f"meta{path} has unsupported type {t.__name__} (allowed: None, bool, int, float, str, bytes, list, dict)"
    )


@dataclass(frozen=True)
class FrameHeader:
    """Everything a frame says about its array; validated on construction.

    ``meta`` and ``lane`` are plain dicts and can be mutated after construction;
    encode_frame re-validates the header, so a mutated header cannot reach the wire.
    Because of those dicts a FrameHeader is not hashable.

    Parameters
    ----------
    schema : int
        Wire schema version, must equal SCHEMA_VERSION.
    run : str
        Identifier of the simulation run.
    producer : str
        Name of the service that produced the frame.
    port : str
        Name of the producer's output port.
    iteration : int
        Loop iteration counter, >= 0 (at most 2**64 - 1).
    time_s : float
        Simulated time of the frame, seconds, finite and >= 0.
    dtype : str
        Canonical numpy dtype name from DTYPES ("float32", "complex64", ...); the payload is
        always little-endian.
    shape : tuple of int
        Array shape, 0..8 ints >= 0, C order.
    units : str, default ""
        Physical units of the array values ("m", "rad", "arcsec", "" for none).
    meta : dict of str to Any, optional
        Free-form str-keyed dict of None/bool/int/float/str/bytes/list/dict, lists/dicts nested
        at most MAX_META_DEPTH deep; default empty.
    lane : dict or None, default None
        None for an inline payload, or a shared-memory lane descriptor
        ``{"segment": str, "slot": int, "seq": int, "offset": int, "nbytes": int}``; then the
        inline payload is empty and the array lives at ``offset`` (multiple of 64 bytes) in
        ``segment``.

    Raises
    ------
    FrameError
        Naming the first field of the wrong type or out of range.
    """

    schema: int
    run: str
    producer: str
    port: str
    iteration: int
    time_s: float
    dtype: str
    shape: tuple[int, ...]
    units: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    lane: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def itemsize(self) -> int:
        """Bytes per array element."""
        return DTYPES[self.dtype].itemsize

    @property
    def nbytes(self) -> int:
        """Size of the array in bytes: prod(shape) * itemsize."""
        return math.prod(self.shape) * DTYPES[self.dtype].itemsize

    @property
    def inline_nbytes(self) -> int:
        """Bytes of payload carried in the frame itself: 0 for lane frames, else nbytes."""
        return 0 if self.lane is not None else self.nbytes

    @property
    def np_dtype(self) -> np.dtype:
        """The little-endian numpy dtype of the payload."""
        return DTYPES[self.dtype]

    def validate(self) -> None:
        """Check every field's type and range.

        Raises
        ------
        FrameError
            Naming the first bad field.
        """
        if not _is_int(self.schema):
            raise FrameError(f"schema must be an int, got {type(self.schema).__name__}")
        if self.schema != SCHEMA_VERSION:
            raise FrameError(f"schema {self.schema} is not supported (this codec speaks {SCHEMA_VERSION})")
        _check_str("run", self.run)
        _check_str("producer", self.producer)
        _check_str("port", self.port)
        _check_uint("iteration", self.iteration)
        t = self.time_s
        if type(t) is not float:
            raise FrameError(f"time_s must be a float, got {type(t).__name__} {_brief(t)}")
        if not math.isfinite(t) or t < 0.0:
            raise FrameError(f"time_s must be finite and >= 0, got {t!r}")
        if type(self.dtype) is not str or self.dtype not in DTYPES:
            raise FrameError(f"dtype {_brief(self.dtype)} is not allowed (allowed: {', '.join(DTYPES)})")
        self._validate_shape()
        _check_str("units", self.units)
        if type(self.meta) is not dict:
            raise FrameError(f"meta must be a dict, got {type(self.meta).__name__}")
        for k, v in self.meta.items():
            if type(k) is not str:
                raise FrameError(f"meta has a non-str key {_brief(k)}")
            _check_meta_value(f"[{_brief(k)}]", v, 1)
        if self.lane is not None:
            self._validate_lane()

    def _validate_shape(self) -> None:
        shape = self.shape
        if type(shape) is not tuple:
            raise FrameError(f"shape must be a tuple, got {type(shape).__name__}")
        if len(shape) > MAX_NDIM:
            raise FrameError(f"shape has {len(shape)} dims, at most {MAX_NDIM} allowed")
        itemsize = DTYPES[self.dtype].itemsize
        # Bound the product of the non-zero dims, not just the total size: an empty
        # shape like (0, 2**60, 2**60) has nbytes 0 but numpy refuses to build it.
        capacity = itemsize
        for i, n in enumerate(shape):
            if not _is_int(n):
                raise FrameError(f"shape[{i}] must be an int, got {type(n).__name__} {_brief(n)}")
            if n < 0:
                raise FrameError(f"shape[{i}] must be >= 0, got {_brief(n)}")
            if n:
                capacity *= n
                if capacity > MAX_PAYLOAD_BYTES:
                    raise FrameError(
                        f"shape ({', '.join(_brief(n) for n in shape)}) of {self.dtype} is larger than "
                        f"{MAX_PAYLOAD_BYTES} bytes"
                    )

    def _validate_lane(self) -> None:
        lane = self.lane
        if type(lane) is not dict:
            raise FrameError(f"lane must be a dict or None, got {type(lane).__name__}")
        keys = set(lane)
        if keys != set(_LANE_KEYS):
            missing = sorted(set(_LANE_KEYS) - keys)
            unknown = sorted(_brief(k) for k in keys - set(_LANE_KEYS))
            raise FrameError(f"lane keys wrong: missing {missing}, unknown {unknown}")
        seg = lane["segment"]
        if type(seg) is not str or not _SEGMENT_RE.fullmatch(seg):
            raise FrameError(
                f"lane segment {_brief(seg)} must be a str of 1-255 chars from [A-Za-z0-9._-], not starting with '.'"
            )
        _check_uint("lane slot", lane["slot"])
        _check_uint("lane seq", lane["seq"])
        off = _check_uint("lane offset", lane["offset"])
        if off % PAYLOAD_ALIGN:
            raise FrameError(f"lane offset {off} is not a multiple of {PAYLOAD_ALIGN}")
        nb = _check_uint("lane nbytes", lane["nbytes"])
        if nb != self.nbytes:
            raise FrameError(f"lane nbytes is {nb}, header says {self.dtype} {self.shape} = {self.nbytes} bytes")


_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(FrameHeader))
_FIELD_SET = frozenset(_FIELD_NAMES)


def make_header(
    run: str,
    producer: str,
    port: str,
    iteration: int,
    time_s: float,
    array_or_spec: np.ndarray | tuple[Any, tuple[int, ...]],
    units: str = "",
    meta: dict[str, Any] | None = None,
    lane: dict[str, Any] | None = None,
) -> FrameHeader:
    """Build a validated FrameHeader for an array, or for a ``(dtype, shape)`` spec.

    Convenience over the strict constructor: numpy integer ``iteration``, int/numpy
    ``time_s`` (seconds), any numpy dtype-like (``np.float32``, "f4", "<f4") and
    numpy-int shape entries are normalised.  A big-endian dtype is rejected.

    Parameters
    ----------
    run : str
        Identifier of the simulation run.
    producer : str
        Name of the producing service.
    port : str
        Its output port.
    iteration : int
        Loop iteration, >= 0 (a numpy integer is accepted).
    time_s : float
        Simulated time of the frame in seconds, finite and >= 0 (an int or numpy number is
        accepted).
    array_or_spec : ndarray or tuple of (dtype-like, tuple of int)
        The array (its dtype and shape are taken), or ``(dtype, shape)``.
    units : str, optional
        Physical units of the values; default "".
    meta : dict of str to Any or None, optional
        Free-form metadata; None (default): an empty dict. It is copied (shallowly).
    lane : dict or None, optional
        A lane descriptor (see :class:`FrameHeader`); None (default): an inline frame.

    Returns
    -------
    FrameHeader
        The validated header.

    Raises
    ------
    FrameError
        If the spec is not an array or ``(dtype, shape)``, the dtype is big-endian, or a field is
        invalid.
    """
    try:
        if isinstance(array_or_spec, np.ndarray):
            dt, shape = array_or_spec.dtype, array_or_spec.shape
        elif isinstance(array_or_spec, tuple) and len(array_or_spec) == 2:
            dt = np.dtype(array_or_spec[0])
            shape = tuple(int(n) if isinstance(n, np.integer) else n for n in array_or_spec[1])
        else:
            raise FrameError(
                f"make_header needs an ndarray or a (dtype, shape) tuple, got {type(array_or_spec).__name__}"
            )
        if dt.byteorder == ">":
            raise FrameError(f"dtype {dt.str} is big-endian; frames are little-endian")
        name = dt.name if dt.fields is None else str(dt)
    except FrameError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise FrameError(f"make_header: bad array spec {_brief(array_or_spec)}: {e}") from e
    if isinstance(iteration, np.integer):
        iteration = int(iteration)
    if isinstance(time_s, (int, np.integer, np.floating)) and not isinstance(time_s, bool):
        try:
            time_s = float(time_s)
        except OverflowError as e:  # an int too large for a float
            raise FrameError(f"time_s {_brief(time_s)} does not fit in a float") from e
    if type(meta) is dict:
        meta = dict(meta)  # shallow copy: the caller may keep mutating theirs
    elif meta is None:
        meta = {}
    return FrameHeader(
        schema=SCHEMA_VERSION,
        run=run,
        producer=producer,
        port=port,
        iteration=iteration,
        time_s=time_s,
        dtype=name,
        shape=shape,
        units=units,
        meta=meta,
        lane=lane,
    )


def _pack_header(header: FrameHeader) -> bytes:
    """Validate ``header`` (again: meta/lane are mutable) and msgpack it."""
    if not isinstance(header, FrameHeader):
        raise FrameError(f"header must be a FrameHeader, got {type(header).__name__}")
    header.validate()
    d = {name: getattr(header, name) for name in _FIELD_NAMES}
    try:
        packed = msgpack.packb(d, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:
        # e.g. a str with a lone surrogate cannot be UTF-8 encoded.
        raise FrameError(f"header cannot be encoded: {e}") from e
    if len(packed) > MAX_HEADER_BYTES:
        raise FrameError(f"header is {len(packed)} bytes, at most {MAX_HEADER_BYTES} allowed")
    return packed


def _check_array(header: FrameHeader, array: Any) -> None:
    """Check that ``array`` is exactly what ``header`` describes (None for lane frames)."""
    if header.lane is not None:
        if array is not None:
            raise FrameError("header has a lane descriptor, so the inline payload must be empty: pass array=None")
        return
    if array is None:
        raise FrameError(f"no array given for an inline frame of {header.dtype} {header.shape}")
    if not isinstance(array, np.ndarray) or isinstance(array, np.ma.MaskedArray):
        raise FrameError(f"array must be a numpy ndarray, got {type(array).__name__}")
    dt = array.dtype
    if dt.byteorder == ">":
        raise FrameError(f"array dtype {dt.str} is big-endian; frames are little-endian")
    if dt != DTYPES[header.dtype]:
        raise FrameError(f"array dtype is {dt}, header says {header.dtype}")
    if array.shape != header.shape:
        raise FrameError(f"array shape is {array.shape}, header says {header.shape}")
    if not array.flags.c_contiguous:
        # Silently copying would hide a performance bug at the call site.
        raise FrameError("array is not C-contiguous; pass np.ascontiguousarray(array)")


def frame_size(header: FrameHeader) -> int:
    """Return the total size in bytes of the frame ``header`` encodes to.

    Parameters
    ----------
    header : FrameHeader
        The header (validated again).

    Returns
    -------
    int
        Prefix + msgpack header + padding + inline payload, in bytes.

    Raises
    ------
    FrameError
        If the header is invalid or its encoding exceeds MAX_HEADER_BYTES.
    """
    packed = _pack_header(header)
    return _align(_PREFIX_LEN + len(packed)) + header.inline_nbytes


def encode_frame(header: FrameHeader, array: np.ndarray | None) -> bytes:
    """Encode ``header`` and ``array`` into one frame.

    The payload is copied exactly once: ``bytes.join`` sizes the result once and copies each piece
    straight from its buffer (a bytearray would need a second copy to become bytes).

    Parameters
    ----------
    header : FrameHeader
        The header (validated again).
    array : ndarray or None
        Exactly ``header.dtype`` (little-endian) and ``header.shape``, C-contiguous; None when
        ``header.lane`` is set.

    Returns
    -------
    bytes
        The frame, immutable.

    Raises
    ------
    FrameError
        If the header is invalid or the array does not match it.
    """
    packed = _pack_header(header)
    _check_array(header, array)
    hl = len(packed)
    pad = _align(_PREFIX_LEN + hl) - _PREFIX_LEN - hl
    parts: list[Any] = [_PREFIX.pack(MAGIC, hl), packed, bytes(pad)]
    if array is not None and array.size:
        # A contiguous ndarray exports a simple byte buffer: no intermediate copy.
        parts.append(array)
    try:
        return b"".join(parts)
    except (TypeError, ValueError, BufferError, MemoryError) as e:
        raise FrameError(f"cannot build frame: {e}") from e


def encode_frame_into(header: FrameHeader, array: np.ndarray | None, out: Any) -> int:
    """Encode a frame into the start of a preallocated writable buffer; return its size.

    The payload is copied once, by memoryview assignment.

    Parameters
    ----------
    header : FrameHeader
        The header (validated again).
    array : ndarray or None
        As for :func:`encode_frame`.
    out : writable buffer
        Any writable C-contiguous buffer (bytearray, shared-memory buffer, ...) of at least
        ``frame_size(header)`` bytes; bytes beyond the frame are left alone.

    Returns
    -------
    int
        The frame's size in bytes.

    Raises
    ------
    FrameError
        If the header is invalid, the array does not match it, or ``out`` is not a writable
        C-contiguous buffer large enough.
    """
    packed = _pack_header(header)
    _check_array(header, array)
    try:
        mv = memoryview(out)
    except TypeError as e:
        raise FrameError(f"out must be a writable buffer, got {type(out).__name__}") from e
    if mv.readonly or not mv.c_contiguous:
        raise FrameError("out must be a writable C-contiguous buffer")
    if mv.format != "B" or mv.ndim != 1:
        try:
            mv = mv.cast("B")
        except (TypeError, ValueError) as e:
            raise FrameError(f"out cannot be viewed as bytes: {e}") from e
    hl = len(packed)
    offset = _align(_PREFIX_LEN + hl)
    total = offset + header.inline_nbytes
    if mv.nbytes < total:
        raise FrameError(f"out is {mv.nbytes} bytes, the frame needs {total}")
    _PREFIX.pack_into(mv, 0, MAGIC, hl)
    mv[_PREFIX_LEN : _PREFIX_LEN + hl] = packed
    mv[_PREFIX_LEN + hl : offset] = bytes(offset - _PREFIX_LEN - hl)
    if array is not None and array.size:
        # reshape(-1) of a C-contiguous array is a view; the assignment is the one copy. (The ignore:
        # numpy's stubs declare ndarray.__buffer__ only for Python >= 3.12, so mypy sees no buffer.)
        mv[offset:total] = array.reshape(-1).view(np.uint8)  # type: ignore[call-overload]
    return total


def _reject_ext(code: int, data: bytes) -> Any:
    raise FrameError(f"msgpack ext type {code} is not allowed in a frame header")


def _as_bytes_view(buf: Any) -> memoryview:
    """Return a read-only, 1-D, byte-format view of ``buf`` (bytes, bytearray, memoryview...)."""
    try:
        mv = memoryview(buf)
    except TypeError as e:
        raise FrameError(f"frame must be a bytes-like object, got {type(buf).__name__}") from e
    if not mv.c_contiguous:
        raise FrameError("frame buffer is not contiguous")
    if mv.format != "B" or mv.ndim != 1:
        try:
            mv = mv.cast("B")
        except (TypeError, ValueError) as e:
            raise FrameError(f"frame buffer cannot be viewed as bytes: {e}") from e
    # Read-only so the array view handed out cannot write into the caller's buffer.
    return mv.toreadonly()


def _parse(mv: memoryview) -> tuple[FrameHeader, int]:
    """Validate the whole frame in ``mv``; return the header and the payload offset (bytes).

    The checks run in the frame's own order: prefix, msgpack header, header fields, padding and payload.
    """
    hl = _header_length(mv)
    header = _header_from_map(_unpack_header(mv, hl))
    return header, _payload_offset(mv, hl, header)


def _header_length(mv: memoryview) -> int:
    """Check the fixed prefix (magic, header length) of the frame in ``mv``; return the header length (bytes)."""
    size = mv.nbytes
    if size < _PREFIX_LEN:
        raise FrameError(f"frame is {size} bytes, shorter than the {_PREFIX_LEN}-byte prefix")
    magic, hl = _PREFIX.unpack_from(mv, 0)
    if magic != MAGIC:
        raise FrameError(f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if hl > MAX_HEADER_BYTES:
        raise FrameError(f"header_len is {hl}, at most {MAX_HEADER_BYTES} allowed")
    if _PREFIX_LEN + hl > size:
        raise FrameError(f"header_len is {hl} but only {size - _PREFIX_LEN} bytes follow the prefix")
    if hl == 0:
        raise FrameError("header_len is 0")
    return hl


def _unpack_header(mv: memoryview, hl: int) -> dict:
    """Return the msgpack map of ``hl`` bytes after the prefix, every allocation bounded by ``hl``."""
    try:
        # Every max_*_len is bounded by hl: an n-element container needs >= n bytes,
        # so honest headers always fit and hostile ones cannot ask for more.
        # msgpack's own fixed parse stack bounds nesting (StackError, a ValueError).
        d = msgpack.unpackb(
            mv[_PREFIX_LEN : _PREFIX_LEN + hl],
            raw=False,
            strict_map_key=True,
            use_list=True,
            timestamp=0,
            ext_hook=_reject_ext,
            max_str_len=hl,
            max_bin_len=hl,
            max_array_len=hl,
            max_map_len=hl,
            max_ext_len=0,
        )
    except FrameError:
        raise
    except (msgpack.UnpackException, ValueError, TypeError, OverflowError, RecursionError, MemoryError) as e:
        # ExtraData (trailing bytes), StackError, FormatError, UnicodeDecodeError, ...
        raise FrameError(f"header is not valid msgpack: {type(e).__name__}: {e!s:.200}") from e
    if type(d) is not dict:
        raise FrameError(f"header must be a msgpack map, got {type(d).__name__}")
    return d


def _header_from_map(d: dict) -> FrameHeader:
    """Return a FrameHeader from the decoded map ``d`` (its ``shape`` list becomes a tuple in place)."""
    # Schema first: a future schema may have other keys, and this message is the useful one.
    if "schema" in d and d["schema"] != SCHEMA_VERSION:
        s = d["schema"]
        raise FrameError(f"schema {_brief(s)} is not supported (this codec speaks {SCHEMA_VERSION})")
    keys = d.keys()
    if keys != _FIELD_SET:
        missing = sorted(_FIELD_SET - keys)
        unknown = sorted(_brief(k) for k in keys - _FIELD_SET)
        raise FrameError(f"header keys wrong: missing {missing}, unknown {unknown}")
    shape = d["shape"]
    if type(shape) is not list:
        raise FrameError(f"shape must be a msgpack array, got {type(shape).__name__}")
    if len(shape) > MAX_NDIM:
        raise FrameError(f"shape has {len(shape)} dims, at most {MAX_NDIM} allowed")
    d["shape"] = tuple(shape)
    try:
        return FrameHeader(**d)  # __post_init__ validates every field
    except FrameError:
        raise
    except (TypeError, ValueError, OverflowError, RecursionError) as e:  # defensive
        raise FrameError(f"header invalid: {type(e).__name__}: {e!s:.200}") from e


def _payload_offset(mv: memoryview, hl: int, header: FrameHeader) -> int:
    """Check the zero padding after the header and the payload's length; return the payload offset (bytes)."""
    size = mv.nbytes
    offset = _align(_PREFIX_LEN + hl)
    if size < offset:
        raise FrameError(f"frame is {size} bytes, truncated inside the padding (payload at {offset})")
    pad = mv[_PREFIX_LEN + hl : offset]
    if pad.tobytes().count(0) != len(pad):
        raise FrameError("padding between header and payload is not all zero")
    want = header.inline_nbytes
    got = size - offset
    if got != want:
        if header.lane is not None:
            raise FrameError(f"payload is {got} bytes, but a lane frame's inline payload must be empty")
        raise FrameError(f"payload is {got} bytes, header says {header.dtype} {header.shape} = {want} bytes")
    return offset


def decode_header(buf: Any) -> tuple[FrameHeader, int]:
    """Validate a whole frame and return ``(header, payload_offset)`` without the array.

    The same checks as decode_frame are made (including payload length and zero padding).

    Parameters
    ----------
    buf : bytes-like
        Bytes, bytearray, memoryview or any C-contiguous buffer holding exactly one frame.

    Returns
    -------
    header : FrameHeader
        The validated header.
    payload_offset : int
        Offset of the payload in bytes from the start of ``buf``, a multiple of 64.

    Raises
    ------
    FrameError
        On any malformed input, and nothing else.
    """
    return _parse(_as_bytes_view(buf))


def decode_frame(buf: Any) -> tuple[FrameHeader, np.ndarray | None]:
    """Decode a frame; return ``(header, array)``.

    Parameters
    ----------
    buf : bytes-like
        Bytes, bytearray, memoryview or any C-contiguous buffer holding exactly one frame.

    Returns
    -------
    header : FrameHeader
        The validated header.
    array : ndarray or None
        A read-only numpy view on ``buf`` (no copy) with ``header.dtype`` (little-endian) and
        ``header.shape``, or None for a lane frame (the array then lives in the segment named by
        ``header.lane``). The view keeps ``buf`` alive; a bytearray cannot be resized while a view
        on it exists.

    Raises
    ------
    FrameError
        On any malformed input, and nothing else.
    """
    mv = _as_bytes_view(buf)
    header, offset = _parse(mv)
    if header.lane is not None:
        return header, None
    try:
        # frombuffer on a read-only memoryview gives an array whose WRITEABLE flag
        # cannot be switched back on (np.ndarray(buffer=...) would allow it).
        arr = np.frombuffer(mv, dtype=DTYPES[header.dtype], count=math.prod(header.shape), offset=offset).reshape(
            header.shape
        )
    except (ValueError, TypeError, MemoryError) as e:  # defensive: sizes are checked above
        raise FrameError(f"cannot view payload as {header.dtype} {header.shape}: {e}") from e
    return header, arr
