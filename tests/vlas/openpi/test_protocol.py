"""The wire codec: byte for byte openpi's on valid frames, and nothing but numbers built from hostile ones."""

from __future__ import annotations

import resource

import msgpack
import numpy as np
import pytest
from openpi_client import msgpack_numpy as openpi

from vlasteer.errors import ConfigError
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.protocol import FrameError
from vlasteer.vlas.openpi.protocol import WireLimits

NUMERIC = ["|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8", ">f4", ">i8"]


def _valid_frames() -> list[object]:
    rng = np.random.default_rng(0)
    frames: list[object] = []
    for spec in NUMERIC:
        dtype = np.dtype(spec)
        values = rng.integers(0, 2, (2, 3, 4)) if dtype.kind == "b" else rng.uniform(-100, 100, (2, 3, 4))
        array = values.astype(dtype)
        frames += [array, array[0, 0, 0], np.zeros((0, 3), dtype), array.transpose(2, 0, 1), array[..., ::2]]
    frames.append(np.array(3.5, np.float32))  # a 0-d array, not a scalar
    frames.append(
        {
            "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.normal(size=8),
            "prompt": "put both the alphabet soup and the tomato sauce in the basket",
            "noise_seed": 2**62,
            "nested": {"list": [1, 2.5, None, True, "x", b"raw"], "scalar": np.float64(1.25)},
            b"bytes key": -7,
        }
    )
    frames.append({"actions": rng.normal(size=(10, 7)), "server_timing": {"infer_ms": 12.5}})
    return frames


def _same(a: object, b: object) -> bool:
    """Equal in value, type, dtype, shape and bytes, recursively."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return (
            a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
            and a.flags.writeable == b.flags.writeable
        )
    if isinstance(a, np.generic):
        return a.dtype == b.dtype and a.tobytes() == b.tobytes()
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("index", range(len(_valid_frames())))
def test_encodes_and_decodes_byte_for_byte_as_openpi(index):
    value = _valid_frames()[index]
    frame = openpi.packb(value)
    assert protocol.packb(value) == frame  # encoding: the same bytes
    ours, theirs = protocol.unpackb(frame), openpi.unpackb(frame)
    assert _same(ours, theirs)  # decoding: the same objects...
    assert openpi.packb(ours) == openpi.packb(theirs) == frame  # ...that re-encode to the same bytes


def _ndarray(dtype: str, data: bytes = b"A" * 8, shape: object = (1,)) -> bytes:
    entry = {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}
    return msgpack.packb({"prompt": "x", "evil": entry})


@pytest.mark.parametrize("dtype", ["|O", "|V8", "<c8", "|S8", "<U2", "<M8[s]", "<m8[s]", "f8,i4", "(2,)f4"])
def test_non_numeric_arrays_are_refused_before_they_exist(dtype):
    # |O is the SIGSEGV of issue 16: eight attacker bytes read as a pointer. Refused, never built.
    with pytest.raises(FrameError, match=r"not allowed|not a numpy dtype"):
        protocol.unpackb(_ndarray(dtype))


@pytest.mark.parametrize("dtype", ["V", "|O", "<U4", "|S3", "<c16", "<M8[D]"])
def test_non_numeric_scalars_are_refused_without_allocating(dtype):
    n = 200 * 2**20  # np.void(N) would allocate N bytes from this 60-byte frame
    frame = msgpack.packb({"prompt": "x", "x": {b"__npgeneric__": True, b"data": n, b"dtype": dtype}})
    assert len(frame) < 100
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(FrameError, match=r"not allowed|not a numpy dtype"):
        protocol.unpackb(frame)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 50_000  # KiB: nothing near N


@pytest.mark.parametrize(
    ("data", "shape", "message"),
    [
        (b"A" * 7, (1,), "needs 8 bytes; its data has 7"),
        (b"A" * 9, (1,), "needs 8 bytes; its data has 9"),
        (b"A" * 8, (2**40, 2**40), "needs"),  # a shape that claims petabytes: no allocation
        (b"A" * 8, (-1,), "non-negative"),
        (b"A" * 8, (True,), "non-negative ints"),
        (b"A" * 8, "8", "list"),
        (b"A" * 8, [1] * 40, "at most 32"),
        ("AAAAAAAA", (1,), "bin bytes"),
    ],
)
def test_array_shape_and_byte_count_are_checked_against_the_data(data, shape, message):
    with pytest.raises(FrameError, match=message):
        protocol.unpackb(_ndarray("<f8", data, shape))


@pytest.mark.parametrize(
    ("data", "dtype", "message"),
    [
        (300, "|i1", "out of range"),
        (-1, "<u8", "out of range"),
        (2**63, "<i8", "out of range"),
        ("1", "<i4", "needs a Python int"),
        (1.5, "<i4", "needs a Python int"),
        (1, "|b1", "needs a Python bool"),
        (b"\x00" * 8, "<f8", "needs a Python float"),
    ],
)
def test_scalars_need_a_value_of_their_kind(data, dtype, message):
    frame = msgpack.packb({b"__npgeneric__": True, b"data": data, b"dtype": dtype})
    with pytest.raises(FrameError, match=message):
        protocol.unpackb(frame)


def test_dtype_spellings_are_bounded():
    with pytest.raises(FrameError, match="short string"):
        protocol.unpackb(_ndarray("<f8" + " " * 100))
    with pytest.raises(FrameError, match="short string"):
        protocol.unpackb(_ndarray(None))  # type: ignore[arg-type]


def test_nested_container_headers_cannot_make_the_unpacker_allocate():
    # Each header claims 65535 entries; msgpack would reserve every level's list before reading it.
    frame = (b"\xdc\xff\xff") * 1000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(FrameError, match="not msgpack"):
        protocol.unpackb(frame)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 50_000
    with pytest.raises(FrameError, match="not msgpack"):
        protocol.unpackb(b"\x91" * 5000 + b"\xc0")  # too deep
    with pytest.raises(FrameError, match="not msgpack"):
        protocol.unpackb(openpi.packb({"a": 1})[:-1])  # truncated


def test_encoding_refuses_what_decoding_would_refuse():
    with pytest.raises(FrameError, match="cannot send"):
        protocol.packb({"x": np.array(["a"])})
    with pytest.raises(FrameError, match="cannot send"):
        protocol.packb({"x": np.array([object()])})


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_are_named(bad):
    state = np.zeros(8, np.float32)
    state[3] = bad
    with pytest.raises(FrameError, match="'observation/state' has NaN or infinite"):
        protocol.check_finite({"observation/state": state, "prompt": "x"})
    with pytest.raises(FrameError, match="'s' has NaN"):
        protocol.check_finite({"s": np.float32(bad)})
    with pytest.raises(FrameError, match="'f' has NaN"):
        protocol.check_finite({"f": float(bad)})
    protocol.check_finite({"ok": np.full(3, 1e38, np.float32), "i": np.arange(3), "b": True, "p": "nan"})


def test_prompt_length_and_limit_validation():
    protocol.check_prompt({"prompt": "x" * 2000}, WireLimits())
    with pytest.raises(FrameError, match="2001 characters; the limit is 2000"):
        protocol.check_prompt({"prompt": "x" * 2001}, WireLimits())
    assert WireLimits(max_frame_mb=1.5).max_frame_bytes == 1_572_864
    with pytest.raises(ConfigError, match="max_frame_mb"):
        WireLimits(max_frame_mb=0)
    with pytest.raises(ConfigError, match="max_prompt_chars"):
        WireLimits(max_prompt_chars=0)
