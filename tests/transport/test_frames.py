"""Tests for the frame codec (aosim.transport.frames).

Three parts: round-trips, specific rejections (each with the message checked), and a
differential fuzz test that compares decode_frame against a small, independent
reference validator written from the spec below.
"""

from __future__ import annotations

import math
import re
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aosim.errors import AosimError, FrameError
from aosim.transport.frames import (
    DTYPES,
    MAGIC,
    MAX_HEADER_BYTES,
    SCHEMA_VERSION,
    FrameHeader,
    decode_frame,
    decode_header,
    encode_frame,
    encode_frame_into,
    frame_size,
    make_header,
)

ALL_DTYPES = [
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
]
FIELDS = ["schema", "run", "producer", "port", "iteration", "time_s", "dtype", "shape", "units", "meta", "lane"]


# --------------------------------------------------------------------------- helpers


def _sample(dtype: str, shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    """A deterministic array of any whitelisted dtype with non-trivial content."""
    rng = np.random.default_rng(seed)
    n = math.prod(shape)
    if dtype == "bool":
        return rng.integers(0, 2, n).astype(bool).reshape(shape)
    dt = np.dtype(dtype)
    raw = rng.integers(0, 256, n * dt.itemsize, dtype=np.uint8).tobytes()
    arr = np.frombuffer(raw, dtype=dt).copy().reshape(shape)
    if dt.kind in "fc":  # keep floats finite so array_equal is meaningful
        arr = np.asarray(np.nan_to_num(arr, nan=1.5, posinf=2.5, neginf=-2.5))
    return arr


def _header_dict(**over):
    d = dict(
        schema=1,
        run="run-1",
        producer="wfs",
        port="slopes",
        iteration=7,
        time_s=0.25,
        dtype="float32",
        shape=[2, 2],
        units="rad",
        meta={},
        lane=None,
    )
    d.update(over)
    return d


def _raw_frame(header, payload=b"", *, header_len=None, pad=None) -> bytes:
    """Assemble a frame by hand, bypassing every encoder check (for hostile inputs)."""
    packed = header if isinstance(header, bytes) else msgpack.packb(header, use_bin_type=True)
    hl = len(packed) if header_len is None else header_len
    if pad is None:
        pad = bytes(-(8 + len(packed)) % 64)
    return MAGIC + struct.pack("<I", hl) + packed + pad + payload


def _reject(buf, pattern: str) -> FrameError:
    with pytest.raises(FrameError, match=pattern) as ei:
        decode_frame(buf)
    return ei.value


def _valid_header(**over) -> FrameHeader:
    kw = dict(
        run="run-1",
        producer="wfs",
        port="slopes",
        iteration=7,
        time_s=0.25,
        array_or_spec=("float32", (2, 2)),
        units="rad",
    )
    kw.update(over)
    return make_header(**kw)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("dtype", ALL_DTYPES)
@pytest.mark.parametrize("shape", [(), (0,), (3,), (2, 3), (1, 2, 1, 2, 1, 2, 1, 2), (4, 0, 2)])
def test_roundtrip_every_dtype_and_shape(dtype, shape):
    arr = _sample(dtype, shape, seed=len(shape))
    h = make_header("r", "wfs", "out", 3, 1.5, arr, units="m")
    assert h.dtype == dtype and h.shape == shape
    assert h.nbytes == arr.nbytes
    buf = encode_frame(h, arr)
    assert isinstance(buf, bytes)
    h2, a2 = decode_frame(buf)
    assert h2 == h
    assert a2.dtype == arr.dtype and a2.shape == shape
    assert np.array_equal(a2, arr)
    _, off = decode_header(buf)
    assert off % 64 == 0 and len(buf) == off + arr.nbytes


def test_header_exposes_nbytes_and_wire_layout():
    arr = np.zeros((4, 4), np.float32)
    h = make_header("r", "wfs", "out", 0, 0.0, arr)
    assert h.nbytes == 64 and h.schema == SCHEMA_VERSION
    buf = encode_frame(h, arr)
    assert buf[:4] == b"AOF1"
    hl = struct.unpack_from("<I", buf, 4)[0]
    assert msgpack.unpackb(buf[8 : 8 + hl])["dtype"] == "float32"
    off = -(-(8 + hl) // 64) * 64
    assert set(buf[8 + hl : off]) <= {0}
    assert buf[off:] == arr.tobytes()


def test_decoded_array_is_readonly_view_without_copy():
    arr = np.arange(12, dtype=np.float64).reshape(3, 4)
    buf = bytearray(encode_frame(make_header("r", "p", "o", 0, 0.0, arr), arr))
    _, a = decode_frame(buf)
    assert not a.flags.writeable
    with pytest.raises(ValueError):
        a.flags.writeable = True  # cannot be switched back on: the view itself is read-only
    assert np.shares_memory(a, np.frombuffer(buf, np.uint8))
    _, off = decode_header(buf)
    buf[off : off + 8] = np.float64(42.0).tobytes()  # the view sees the caller's bytes
    assert a[0, 0] == 42.0


@pytest.mark.parametrize("wrap", [bytes, bytearray, memoryview, lambda b: np.frombuffer(b, np.uint8)])
def test_decode_accepts_bytes_like(wrap):
    arr = np.arange(5, dtype=np.int16)
    buf = encode_frame(make_header("r", "p", "o", 1, 2.0, arr), arr)
    h, a = decode_frame(wrap(buf))
    assert np.array_equal(a, arr) and h.iteration == 1


def test_decode_memoryview_of_larger_buffer_slice():
    arr = np.arange(5, dtype=np.int16)
    buf = encode_frame(make_header("r", "p", "o", 1, 2.0, arr), arr)
    big = bytearray(b"\xff" * 10 + buf + b"\xff" * 10)
    _, a = decode_frame(memoryview(big)[10 : 10 + len(buf)])
    assert np.array_equal(a, arr)


def test_nested_meta_roundtrip():
    meta = {
        "none": None,
        "b": True,
        "i": -(2**63),
        "u": 2**64 - 1,
        "f": -1.25e-300,
        "s": "λ/D",
        "raw": b"\x00\xff",
        "empty": {},
        "list": [1, "two", [3.0, [None]]],
        "deep": [[[[[[[[1]]]]]]]],  # 8 levels: the limit
        "nested": {"a": {"b": {"c": [b"x", {"d": False}]}}},
    }
    arr = np.ones(3, np.complex64)
    h = make_header("r", "p", "o", 0, 0.0, arr, meta=meta)
    h2, a2 = decode_frame(encode_frame(h, arr))
    assert h2.meta == meta and np.array_equal(a2, arr)


def test_lane_roundtrip():
    lane = {"segment": "aosim.run-1_wfs", "slot": 3, "seq": 99, "offset": 128, "nbytes": 4096}
    h = make_header("r", "wfs", "pixels", 5, 0.5, ("uint16", (32, 64)), lane=lane)
    buf = encode_frame(h, None)
    h2, a2 = decode_frame(buf)
    assert a2 is None and h2.lane == lane and h2 == h
    h3, off = decode_header(buf)
    assert h3 == h and off == len(buf)


def test_encode_frame_into_matches_encode_frame():
    arr = _sample("float64", (7, 3))
    h = make_header("r", "p", "o", 2, 3.0, arr, meta={"k": [1, 2]})
    ref = encode_frame(h, arr)
    out = bytearray(b"\xee" * (frame_size(h) + 5))
    n = encode_frame_into(h, arr, out)
    assert n == len(ref) == frame_size(h)
    assert bytes(out[:n]) == ref and out[n:] == b"\xee" * 5
    with pytest.raises(FrameError, match="needs"):
        encode_frame_into(h, arr, bytearray(n - 1))
    with pytest.raises(FrameError, match="writable"):
        encode_frame_into(h, arr, bytes(n))


def test_make_header_normalises_numpy_scalars_and_dtype_likes():
    h = make_header("r", "p", "o", np.int64(4), np.float32(0.5), (np.float32, (np.int64(2), 3)))
    assert (h.iteration, h.time_s, h.dtype, h.shape) == (4, 0.5, "float32", (2, 3))
    assert type(h.iteration) is int and type(h.time_s) is float
    assert make_header("r", "p", "o", 0, 1, ("<c16", [1])).dtype == "complex128"
    with pytest.raises(FrameError, match="big-endian"):
        make_header("r", "p", "o", 0, 0.0, (">f4", (1,)))
    with pytest.raises(FrameError, match="not allowed"):
        make_header("r", "p", "o", 0, 0.0, np.array(["ab"]))
    with pytest.raises(FrameError):
        make_header("r", "p", "o", 0, 0.0, [1, 2, 3])


def test_whitelist_is_exactly_the_spec():
    assert list(DTYPES) == ALL_DTYPES
    assert all(dt.byteorder in "<|" for dt in DTYPES.values())


def test_make_header_meta_handling():
    meta = {"a": 1}
    h = make_header("r", "p", "o", 0, 0.0, ("uint8", (1,)), meta=meta)
    meta["b"] = 2  # the header took a copy
    assert h.meta == {"a": 1}
    with pytest.raises(FrameError, match="meta must be a dict, got list"):
        make_header("r", "p", "o", 0, 0.0, ("uint8", (1,)), meta=[("a", 1)])
    with pytest.raises(FrameError, match="does not fit in a float"):
        make_header("r", "p", "o", 0, 10**400, ("uint8", (1,)))


def test_frame_error_is_an_aosim_error():
    assert issubclass(FrameError, AosimError)


# --------------------------------------------------------------------------- encoder rejections


def test_encode_rejects_non_contiguous():
    arr = np.arange(12, dtype=np.float32).reshape(3, 4).T
    h = make_header("r", "p", "o", 0, 0.0, ("float32", (4, 3)))
    with pytest.raises(FrameError, match="C-contiguous"):
        encode_frame(h, arr)
    encode_frame(h, np.ascontiguousarray(arr))


def test_encode_rejects_big_endian():
    arr = np.arange(4, dtype=">f4")
    h = make_header("r", "p", "o", 0, 0.0, ("float32", (4,)))
    with pytest.raises(FrameError, match="big-endian"):
        encode_frame(h, arr)


@pytest.mark.parametrize(
    "arr,pattern",
    [
        (np.zeros((2, 2), np.float64), "dtype is float64, header says float32"),
        (np.zeros((2, 3), np.float32), r"shape is \(2, 3\), header says \(2, 2\)"),
        ([[0.0, 0.0], [0.0, 0.0]], "ndarray"),
        (None, "no array"),
        (np.ma.zeros((2, 2), np.float32), "ndarray"),
    ],
)
def test_encode_rejects_mismatched_array(arr, pattern):
    with pytest.raises(FrameError, match=pattern):
        encode_frame(_valid_header(), arr)


def test_encode_rejects_array_with_lane():
    lane = {"segment": "seg", "slot": 0, "seq": 0, "offset": 0, "nbytes": 16}
    h = _valid_header(lane=lane)
    with pytest.raises(FrameError, match="inline payload must be empty"):
        encode_frame(h, np.zeros((2, 2), np.float32))


def test_encode_revalidates_mutated_meta():
    h = _valid_header(meta={"a": 1})
    h.meta["bad"] = object()
    with pytest.raises(FrameError, match="unsupported type object"):
        encode_frame(h, np.zeros((2, 2), np.float32))


def test_encode_rejects_unencodable_strings_and_huge_header():
    with pytest.raises(FrameError, match="cannot be encoded"):
        encode_frame(_valid_header(run="\udc80"), np.zeros((2, 2), np.float32))
    with pytest.raises(FrameError, match="header is .* bytes, at most"):
        encode_frame(_valid_header(meta={"big": b"x" * MAX_HEADER_BYTES}), np.zeros((2, 2), np.float32))


@pytest.mark.parametrize(
    "over,pattern",
    [
        (dict(schema=2), "schema 2 is not supported"),
        (dict(schema=True), "schema must be an int"),
        (dict(iteration=True), "iteration must be an int, got bool"),
        (dict(iteration=-1), "iteration must be in"),
        (dict(iteration=2**64), "iteration must be in"),
        (dict(iteration=10**5000), "int of"),  # must not die formatting a huge int
        (dict(time_s=math.nan), "time_s must be finite"),
        (dict(time_s=math.inf), "time_s must be finite"),
        (dict(time_s=-1.0), "time_s must be finite and >= 0"),
        (dict(time_s=1), "time_s must be a float"),
        (dict(dtype="object"), "dtype 'object' is not allowed"),
        (dict(dtype="<f4"), "is not allowed"),
        (dict(shape=[2, 2]), "shape must be a tuple"),
        (dict(shape=(2, -1)), r"shape\[1\] must be >= 0"),
        (dict(shape=(2, 2.0)), r"shape\[1\] must be an int"),
        (dict(shape=(1,) * 9), "9 dims"),
        (dict(shape=(2**20, 2**20, 2**20)), "larger than"),
        (dict(meta={1: "x"}), "non-str key"),
        (dict(meta={"t": (1, 2)}), "unsupported type tuple"),
        (dict(meta={"d": [[[[[[[[[1]]]]]]]]]}), "nested deeper than 8"),
        (dict(meta={"n": np.float64(1.0)}), "unsupported type float64"),
        (dict(run=b"r"), "run must be a str"),
        (dict(lane="seg"), "lane must be a dict"),
    ],
)
def test_header_constructor_rejects(over, pattern):
    kw = dict(
        schema=1,
        run="r",
        producer="p",
        port="o",
        iteration=0,
        time_s=0.0,
        dtype="float32",
        shape=(2, 2),
        units="",
        meta={},
        lane=None,
    )
    kw.update(over)
    with pytest.raises(FrameError, match=pattern):
        FrameHeader(**kw)


# --------------------------------------------------------------------------- decoder rejections


def test_decode_rejects_wrong_schema():
    _reject(_raw_frame(_header_dict(schema=2), bytes(16)), "schema 2 is not supported")
    _reject(_raw_frame(_header_dict(schema=True), bytes(16)), "schema must be an int")
    # A future schema with other keys still gets the schema message.
    _reject(_raw_frame({"schema": 2, "new": 1}), "schema 2 is not supported")


def test_decode_rejects_unknown_key():
    e = _reject(_raw_frame(_header_dict(extra=1), bytes(16)), "unknown")
    assert "'extra'" in str(e)


def test_decode_rejects_missing_key():
    d = _header_dict()
    del d["units"]
    e = _reject(_raw_frame(d, bytes(16)), "missing")
    assert "'units'" in str(e)


@pytest.mark.parametrize(
    "over,pattern",
    [
        (dict(iteration=True), "iteration must be an int, got bool"),
        (dict(iteration=-1), "iteration must be in"),
        (dict(iteration=1.0), "iteration must be an int"),
        (dict(time_s=math.nan), "time_s must be finite"),
        (dict(time_s=-math.inf), "time_s must be finite"),
        (dict(time_s=3), "time_s must be a float"),
        (dict(dtype="object"), "dtype 'object' is not allowed"),
        (dict(dtype="<U4"), "dtype '<U4' is not allowed"),
        (dict(dtype=">f4"), "dtype '>f4' is not allowed"),
        (dict(dtype="float16"), "is not allowed"),
        (dict(dtype=4), "is not allowed"),
        (dict(shape=[2, True]), r"shape\[1\] must be an int, got bool"),
        (dict(shape=[2, -2]), r"shape\[1\] must be >= 0"),
        (dict(shape="22"), "shape must be a msgpack array"),
        (dict(shape=[1] * 9), "9 dims"),
        (dict(run=None), "run must be a str"),
        (dict(units=b"m"), "units must be a str"),
        (dict(meta=[]), "meta must be a dict"),
        (dict(meta={"x": [[[[[[[[[0]]]]]]]]]}), "nested deeper than 8"),
        (dict(lane=[]), "lane must be a dict"),
    ],
)
def test_decode_rejects_bad_field(over, pattern):
    _reject(_raw_frame(_header_dict(**over), bytes(16)), pattern)


def test_decode_rejects_shape_product_overflow():
    # 2**21 ** 3 * 4 bytes = 2**65 bytes: far past the 2**40 cap, and past int64.
    _reject(_raw_frame(_header_dict(shape=[2**21] * 3)), "larger than 1099511627776 bytes")
    # 2**64 - 1 in every dim: the product overflows any fixed-width integer.
    _reject(_raw_frame(_header_dict(shape=[2**64 - 1] * 8)), "larger than")
    # An empty array may not hide huge dims either (numpy could not build it).
    _reject(_raw_frame(_header_dict(shape=[0, 2**40, 2**40])), "larger than 1099511627776 bytes")


def test_decode_rejects_payload_too_short_and_too_long():
    e = _reject(
        _raw_frame(_header_dict(shape=[4, 4]), bytes(100)),
        r"payload is 100 bytes, header says float32 \(4, 4\) = 64 bytes",
    )
    assert isinstance(e, FrameError)
    _reject(_raw_frame(_header_dict(shape=[4, 4]), bytes(63)), "payload is 63 bytes")
    _reject(_raw_frame(_header_dict(shape=[4, 4]), bytes(65)), "payload is 65 bytes")


def test_decode_rejects_nonzero_padding():
    packed = msgpack.packb(_header_dict(), use_bin_type=True)
    padlen = -(8 + len(packed)) % 64
    assert padlen > 0
    pad = bytearray(padlen)
    pad[-1] = 1
    _reject(_raw_frame(packed, bytes(16), pad=bytes(pad)), "padding .* not all zero")


def test_decode_rejects_truncation_inside_padding():
    buf = _raw_frame(_header_dict(shape=[0]))
    _reject(buf[:-1], "truncated inside the padding")


def test_decode_rejects_lane_with_nonempty_payload():
    lane = {"segment": "seg", "slot": 0, "seq": 0, "offset": 0, "nbytes": 16}
    _reject(_raw_frame(_header_dict(lane=lane), bytes(16)), "lane frame's inline payload must be empty")


@pytest.mark.parametrize("segment", ["", "a/b", "../etc", ".hidden", "..", "sp ace", "é", "x" * 256, 7, None, b"seg"])
def test_decode_rejects_lane_with_bad_segment(segment):
    lane = {"segment": segment, "slot": 0, "seq": 0, "offset": 0, "nbytes": 16}
    _reject(_raw_frame(_header_dict(lane=lane)), "lane segment")


def test_lane_segment_name_limits():
    ok = {"segment": "A-z_0.9" + "x" * 248, "slot": 0, "seq": 0, "offset": 0, "nbytes": 16}
    assert len(ok["segment"]) == 255
    decode_frame(_raw_frame(_header_dict(lane=ok)))


@pytest.mark.parametrize(
    "lane_over,pattern",
    [
        (dict(slot=-1), "lane slot must be in"),
        (dict(slot=True), "lane slot must be an int"),
        (dict(seq=1.0), "lane seq must be an int"),
        (dict(offset=32), "lane offset 32 is not a multiple of 64"),
        (dict(nbytes=15), "lane nbytes is 15, header says float32 \\(2, 2\\) = 16 bytes"),
        (dict(extra=1), "lane keys wrong"),
    ],
)
def test_decode_rejects_bad_lane_fields(lane_over, pattern):
    lane = {"segment": "seg", "slot": 0, "seq": 0, "offset": 0, "nbytes": 16}
    lane.update(lane_over)
    _reject(_raw_frame(_header_dict(lane=lane)), pattern)


def test_decode_rejects_lane_with_missing_key():
    lane = {"segment": "seg", "slot": 0, "seq": 0, "offset": 0}
    _reject(_raw_frame(_header_dict(lane=lane)), r"lane keys wrong: missing \['nbytes'\]")


@pytest.mark.parametrize(
    "buf,pattern",
    [
        (b"", "shorter than the 8-byte prefix"),
        (b"AOF1\x00\x00", "shorter than the 8-byte prefix"),
        (b"AOF2" + bytes(60), "bad magic"),
        (b"AOF1" + struct.pack("<I", 0) + bytes(56), "header_len is 0"),
        (b"AOF1" + struct.pack("<I", 2**32 - 1) + bytes(56), "at most 1048576"),
        (b"AOF1" + struct.pack("<I", MAX_HEADER_BYTES) + bytes(56), "only 56 bytes follow"),
        (b"AOF1" + struct.pack("<I", 1) + b"\xc1", "not valid msgpack"),  # reserved byte
        (b"AOF1" + struct.pack("<I", 2) + b"\x01\x02", "not valid msgpack"),  # trailing data
        (b"AOF1" + struct.pack("<I", 1) + b"\x90", "must be a msgpack map"),
        (b"AOF1" + struct.pack("<I", 3) + b"\xa2\xff\xfe", "not valid msgpack"),  # bad UTF-8
        ("AOF1 text", "bytes-like"),
        (12345, "bytes-like"),
    ],
)
def test_decode_rejects_garbage(buf, pattern):
    _reject(buf, pattern)


def test_decode_rejects_non_contiguous_buffer():
    arr = np.arange(5, dtype=np.int16)
    buf = np.frombuffer(encode_frame(make_header("r", "p", "o", 0, 0.0, arr), arr), np.uint8)
    _reject(buf[::2], "not contiguous")


def test_decode_rejects_msgpack_ext_and_timestamp():
    d = _header_dict()
    d["meta"] = {"t": msgpack.ExtType(5, b"abc")}
    _reject(_raw_frame(d, bytes(16)), "not valid msgpack|ext type")
    d["meta"] = {"t": msgpack.Timestamp(1, 0)}
    _reject(_raw_frame(d, bytes(16)), "not valid msgpack|ext type")


def test_decode_rejects_hostile_nesting_and_sizes():
    # 100k nested arrays: msgpack's bounded parse stack refuses, no RecursionError.
    packed = b"\x91" * 100_000 + b"\x00"
    _reject(_raw_frame(packed), "not valid msgpack")
    # A str claiming 4 GiB inside a tiny header must not allocate.
    _reject(_raw_frame(b"\xdb\xff\xff\xff\xff"), "not valid msgpack")
    # An array claiming 2**32 - 1 elements likewise.
    _reject(_raw_frame(b"\xdd\xff\xff\xff\xff"), "not valid msgpack")
    # Deep nesting that msgpack itself accepts, in every field: refused by the
    # field checks without recursing into it (and without repr-ing it in the message).
    nested: list = [0]
    for _ in range(500):
        nested = [nested]
    for key in ("iteration", "run", "shape", "meta", "lane", "dtype", "time_s"):
        raw = _raw_frame(_header_dict(**{key: nested}), bytes(16))
        _reject(raw, "must|not allowed|deeper")
    _reject(_raw_frame(_header_dict(meta={"k": nested}), bytes(16)), "nested deeper than 8")


def test_decode_bytes_in_meta_is_not_unbounded():
    # A bin claiming more bytes than the header holds.
    packed = msgpack.packb(_header_dict(), use_bin_type=True)
    hostile = packed[:-1] + b"\xc6\x00\x10\x00\x00"  # replace lane=None by bin32 of 1 MiB
    _reject(_raw_frame(hostile), "not valid msgpack")


def test_error_message_example():
    with pytest.raises(FrameError) as ei:
        decode_frame(_raw_frame(_header_dict(shape=[4, 4]), bytes(100)))
    assert str(ei.value) == "payload is 100 bytes, header says float32 (4, 4) = 64 bytes"


# --------------------------------------------------------------------------- reference validator

_ITEMSIZE = {
    "bool": 1,
    "uint8": 1,
    "int8": 1,
    "uint16": 2,
    "int16": 2,
    "uint32": 4,
    "int32": 4,
    "float32": 4,
    "uint64": 8,
    "int64": 8,
    "float64": 8,
    "complex64": 8,
    "complex128": 16,
}
_SEG = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")


def _is_uint64(v) -> bool:
    return type(v) is int and 0 <= v < 2**64


def _meta_ok(value, depth_left: int) -> bool:
    """Iterative so hostile depth cannot recurse; depth_left counts containers allowed."""
    stack = [(value, depth_left)]
    while stack:
        v, left = stack.pop()
        if isinstance(v, bool) or v is None or type(v) in (int, float, str, bytes):
            continue
        if type(v) not in (list, dict) or left == 0:
            return False
        if type(v) is dict:
            if any(type(k) is not str for k in v):
                return False
            v = list(v.values())
        stack.extend((x, left - 1) for x in v)
    return True


def _reference_decode(buf: bytes):
    """Independent statement of the spec: (header dict, payload bytes) or None if invalid."""
    if len(buf) < 8 or buf[:4] != b"AOF1":
        return None
    hl = int.from_bytes(buf[4:8], "little")
    if hl == 0 or hl > 2**20 or 8 + hl > len(buf):
        return None
    try:
        d = msgpack.unpackb(buf[8 : 8 + hl], raw=False)
    except Exception:
        return None
    if type(d) is not dict or set(d) != set(FIELDS):
        return None
    if type(d["schema"]) is not int or d["schema"] != 1:
        return None
    if any(type(d[k]) is not str for k in ("run", "producer", "port", "units")):
        return None
    if not _is_uint64(d["iteration"]):
        return None
    t = d["time_s"]
    if type(t) is not float or not (0 <= t < math.inf):
        return None
    if type(d["dtype"]) is not str or d["dtype"] not in _ITEMSIZE:
        return None
    shape = d["shape"]
    if type(shape) is not list or len(shape) > 8 or not all(type(n) is int for n in shape):
        return None
    if any(n < 0 for n in shape):
        return None
    item = _ITEMSIZE[d["dtype"]]
    if math.prod(n for n in shape if n) * item > 2**40:
        return None
    nbytes = math.prod(shape) * item
    if type(d["meta"]) is not dict or not _meta_ok(d["meta"], 9):
        return None
    lane = d["lane"]
    if lane is not None:
        if type(lane) is not dict or set(lane) != {"segment", "slot", "seq", "offset", "nbytes"}:
            return None
        seg = lane["segment"]
        if type(seg) is not str or not (1 <= len(seg) <= 255) or not _SEG.fullmatch(seg):
            return None
        if not all(_is_uint64(lane[k]) for k in ("slot", "seq", "offset", "nbytes")):
            return None
        if lane["offset"] % 64 or lane["nbytes"] != nbytes:
            return None
    off = (8 + hl + 63) // 64 * 64
    if len(buf) < off or any(buf[8 + hl : off]):
        return None
    inline = 0 if lane is not None else nbytes
    if len(buf) - off != inline:
        return None
    return d, buf[off:]


def _packed_fields(h: FrameHeader) -> bytes:
    """Header content in a canonical form; NaN inside meta would make == unreliable."""
    d = {name: getattr(h, name) for name in FIELDS}
    d["shape"] = list(d["shape"])
    return msgpack.packb(d)


def _check_against_reference(buf: bytes) -> None:
    """The property: decode succeeds iff the reference says valid, and they agree."""
    expected = _reference_decode(buf)
    try:
        header, arr = decode_frame(buf)
    except FrameError as e:
        assert expected is None, f"valid frame rejected: {e}"
        assert str(e)  # every error says what was wrong
        return
    assert expected is not None, "invalid frame accepted"
    d, payload = expected
    assert _packed_fields(header) == msgpack.packb({k: d[k] for k in FIELDS})
    if header.lane is None:
        assert arr is not None and arr.shape == header.shape
        assert arr.dtype == np.dtype(header.dtype) and not arr.flags.writeable
        assert arr.tobytes() == payload
    else:
        assert arr is None and payload == b""
    # A decoded header always re-encodes to a frame that decodes to the same thing.
    h2, a2 = decode_frame(encode_frame(header, arr))
    assert _packed_fields(h2) == _packed_fields(header)
    assert (a2 is None) == (arr is None) and (arr is None or a2.tobytes() == arr.tobytes())


# --------------------------------------------------------------------------- strategies

_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.binary(max_size=8),
)
# Random msgpack values, nested deeper than meta allows sometimes.
_msgpack_values = st.recursive(
    _scalars,
    lambda c: st.one_of(st.lists(c, max_size=3), st.dictionaries(st.text(max_size=4), c, max_size=3)),
    max_leaves=12,
)
# Values that are plausible for some field, so replacements often stay (almost) valid.
_near_valid = st.sampled_from(
    [
        0,
        1,
        2,
        -1,
        2**63,
        2**64 - 1,
        True,
        False,
        None,
        0.0,
        1.5,
        -0.0,
        math.nan,
        math.inf,
        "",
        "float32",
        "uint8",
        "object",
        "<f4",
        ">f4",
        "complex128",
        [],
        [0],
        [1, 2],
        [2, 2],
        [1] * 9,
        [True],
        {},
        {"a": 1},
        {"segment": "s", "slot": 0, "seq": 0, "offset": 0, "nbytes": 16},
        {"segment": "s", "slot": 0, "seq": 0, "offset": 64, "nbytes": 0},
    ]
)
_replacement = st.one_of(_near_valid, _msgpack_values)


def _meta_strategy(depth: int):
    """Meta values whose container nesting never exceeds the 8-level limit."""
    if depth >= 8:
        return _scalars.filter(lambda v: not (isinstance(v, float) and math.isnan(v)))
    child = _meta_strategy(depth + 1)
    return st.one_of(
        _scalars.filter(lambda v: not (isinstance(v, float) and math.isnan(v))),
        st.lists(child, max_size=2),
        st.dictionaries(st.text(max_size=3), child, max_size=2),
    )


# Built once: constructing strategies inside the composite would re-validate them per example.
_names = st.text(max_size=6)
_META = st.dictionaries(st.text(max_size=3), _meta_strategy(1), max_size=3)
_SEGMENTS = st.from_regex(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,20}", fullmatch=True)
_FINITE_TIMES = st.floats(min_value=0.0, allow_infinity=False, allow_nan=False)


# Per-field values of the right wire type, valid or just out of range, so that a
# replaced field is often still valid and the accept path is exercised too.
_FIELD_VALUES = {
    "schema": st.sampled_from([0, 1, 2, -1, True, 1.0, "1"]),
    "run": st.one_of(st.text(max_size=8), st.binary(max_size=4)),
    "producer": st.one_of(st.text(max_size=8), st.none()),
    "port": st.text(max_size=8),
    "iteration": st.one_of(st.integers(-(2**63), 2**64 - 1), st.booleans(), st.floats()),
    "time_s": st.one_of(st.floats(), st.integers(-2, 2)),
    "dtype": st.one_of(
        st.sampled_from(ALL_DTYPES),
        st.sampled_from(["object", "<U4", ">f4", "<f4", "f4", "float16", "float128", "str", "V8", "M8[ns]"]),
    ),
    "shape": st.lists(st.one_of(st.integers(-1, 4), st.just(2**64 - 1), st.booleans()), max_size=9),
    "units": st.one_of(st.sampled_from(["m", "rad", "arcsec", ""]), st.binary(max_size=2)),
    "meta": st.one_of(_META, _msgpack_values),
    "lane": st.one_of(
        st.none(),
        st.fixed_dictionaries(
            {
                "segment": st.one_of(_SEGMENTS, st.text(max_size=4)),
                "slot": st.integers(-1, 3),
                "seq": st.integers(-1, 3),
                "offset": st.sampled_from([0, 64, 32, 2**64 - 64, -64]),
                "nbytes": st.integers(-1, 200),
            }
        ),
    ),
}


@st.composite
def valid_frames(draw):
    dtype = draw(st.sampled_from(ALL_DTYPES))
    shape = tuple(draw(st.lists(st.integers(0, 3), max_size=8)))
    use_lane = draw(st.booleans())
    meta = draw(_META)
    iteration = draw(st.integers(0, 2**64 - 1))
    time_s = draw(_FINITE_TIMES)
    if use_lane:
        lane = {
            "segment": draw(_SEGMENTS),
            "slot": draw(st.integers(0, 2**64 - 1)),
            "seq": draw(st.integers(0, 2**64 - 1)),
            "offset": 64 * draw(st.integers(0, 2**20)),
            "nbytes": math.prod(shape) * _ITEMSIZE[dtype],
        }
        h = make_header(
            draw(_names),
            draw(_names),
            draw(_names),
            iteration,
            time_s,
            (dtype, shape),
            units=draw(_names),
            meta=meta,
            lane=lane,
        )
        return h, None, encode_frame(h, None)
    arr = _sample(dtype, shape, seed=draw(st.integers(0, 2**16)))
    h = make_header(draw(_names), draw(_names), draw(_names), iteration, time_s, arr, units=draw(_names), meta=meta)
    return h, arr, encode_frame(h, arr)


def _split(buf: bytes):
    hl = int.from_bytes(buf[4:8], "little")
    off = (8 + hl + 63) // 64 * 64
    return msgpack.unpackb(buf[8 : 8 + hl], raw=False), buf[off:]


def _fuzz(n: int):
    """Deterministic (derandomize, no database) and bounded: n examples, ~5 ms each."""
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )


@_fuzz(300)
@given(valid_frames())
def test_fuzz_valid_frames_roundtrip(frame):
    h, arr, buf = frame
    h2, a2 = decode_frame(buf)
    assert h2 == h
    if arr is None:
        assert a2 is None
    else:
        assert a2.tobytes() == arr.tobytes() and a2.shape == arr.shape
    _check_against_reference(buf)


@_fuzz(500)
@given(
    st.one_of(
        st.binary(max_size=300),
        st.binary(max_size=300).map(lambda b: MAGIC + b),
        st.binary(max_size=300).map(lambda b: MAGIC + struct.pack("<I", len(b)) + b),
    )
)
def test_fuzz_random_bytes(buf):
    _check_against_reference(buf)


@_fuzz(700)
@given(valid_frames(), st.data())
def test_fuzz_mutated_frames(frame, data):
    _, _, buf = frame
    kind = data.draw(
        st.sampled_from(
            [
                "bitflip",
                "truncate",
                "extend",
                "replace_field",
                "drop_field",
                "add_field",
                "replace_lane_field",
                "replace_shape_entry",
                "header_len",
                "payload_len",
            ]
        )
    )
    b = bytearray(buf)
    if kind == "bitflip":
        hl = int.from_bytes(b[4:8], "little")
        off = (8 + hl + 63) // 64 * 64
        # Aim at each region explicitly: uniform positions would mostly hit the start.
        # Payload first: flips there keep the frame valid, exercising the accept path.
        regions = [(off, len(b)), (8, 8 + hl), (8 + hl, off), (0, 8), (0, len(b))]
        lo, hi = data.draw(st.sampled_from([r for r in regions if r[1] > r[0]]))
        for _ in range(data.draw(st.integers(1, 4))):
            i = data.draw(st.integers(lo, hi - 1))
            b[i] ^= 1 << data.draw(st.integers(0, 7))
    elif kind == "truncate":
        del b[data.draw(st.integers(0, len(b) - 1)) :]
    elif kind == "extend":
        b += data.draw(st.binary(min_size=1, max_size=80))
    elif kind == "header_len":
        hl = int.from_bytes(b[4:8], "little")
        new = data.draw(st.one_of(st.integers(0, 2**32 - 1), st.integers(max(0, hl - 70), hl + 70)))
        b[4:8] = struct.pack("<I", new)
    else:
        d, payload = _split(buf)
        if kind == "replace_field":
            key = data.draw(st.sampled_from(FIELDS))
            d[key] = data.draw(st.one_of(_FIELD_VALUES[key], _replacement))
        elif kind == "drop_field":
            del d[data.draw(st.sampled_from(FIELDS))]
        elif kind == "add_field":
            d[data.draw(st.text(max_size=6))] = data.draw(_replacement)
        elif kind == "replace_lane_field":
            lane = d["lane"] if d["lane"] is not None else {}
            lane[data.draw(st.sampled_from(["segment", "slot", "seq", "offset", "nbytes", "x"]))] = data.draw(
                _replacement
            )
            d["lane"] = lane
        elif kind == "replace_shape_entry":
            shape = d["shape"] or [1]
            shape[data.draw(st.integers(0, len(shape) - 1))] = data.draw(_replacement)
            d["shape"] = shape
        elif kind == "payload_len":
            payload = payload[:-1] if payload and data.draw(st.booleans()) else payload + b"\x00"
        b = bytearray(_raw_frame(d, payload))
    _check_against_reference(bytes(b))
