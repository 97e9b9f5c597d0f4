"""The openpi websocket protocol, in one place: what travels on the wire and how it is spelled.

1. The client opens a websocket (no compression; default port 8000), optionally with the header
   ``Authorization: Api-Key <key>``.
2. The server sends a msgpack metadata dict first.
3. Each binary frame from the client is msgpack(observation dict); the reply is msgpack(result)
   with ``actions`` (H, A) and timing dicts (``server_timing``, ``policy_timing``, in ms).
4. Arrays travel as ``{b"__ndarray__": True, b"data", b"dtype", b"shape"}`` and numpy scalars as
   ``{b"__npgeneric__": True, b"data", b"dtype"}``, the format of ``openpi_client.msgpack_numpy``.
5. An error is a text frame carrying the traceback, followed by a close (code 1011).
6. ``GET /healthz`` answers 200 without a websocket upgrade.

The codec is ours, not openpi's: ``openpi_client.msgpack_numpy.unpackb`` builds each array inside
its object hook from whatever dtype the peer names, so an object (``|O``) array of attacker-chosen
pointers exists before any caller can look at it, and ``np.void(N)`` allocates N bytes from a
60-byte frame. ``unpackb`` here checks the dtype kind (bool, int, uint, float only), the shape and
the byte count against the data before it constructs anything, and caps msgpack's containers,
whose headers make the C unpacker reserve memory before reading them. On valid frames it decodes
and encodes exactly as openpi does, byte for byte: ``tests/vlas/openpi/test_protocol.py`` checks it against
``openpi_client.msgpack_numpy``, so the tests, not a shared import, keep us from drifting.

One extension, invisible to openpi: a server whose metadata has ``accepts_noise_seed: True``
(``vlasteer serve-vla``) takes an integer ``noise_seed`` per request, which makes sampling over
the wire reproducible. Clients send it only to such servers.
"""

from __future__ import annotations

import math
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError

DEFAULT_PORT = 8000
HEALTH_PATH = "/healthz"
SEED_KEY = "noise_seed"  # optional request key: that row's VLA noise seed (our extension)
SEED_CAPABILITY = "accepts_noise_seed"  # metadata flag of servers that honour SEED_KEY
CONTROL_KEY = "__ctrl__"  # episode_start / episode_end markers from some openpi forks' clients
ERROR_CLOSE_CODE = 1011  # RFC 6455 "internal error", as openpi closes after a traceback frame
# websockets' own defaults (deflate, 1 MiB frames) would reject or slow openpi traffic. Servers
# replace max_size with their WireLimits; clients keep openpi's "no limit".
SOCKET_OPTIONS: dict[str, Any] = {"compression": None, "max_size": None}

NUMERIC_KINDS = frozenset("biuf")
"""dtype kinds an array or scalar may have on the wire: bool, signed and unsigned int, float."""
MAX_CONTAINER_LEN = 1024
"""Most entries in one msgpack list or map. The C unpacker reserves a header's claimed length before
reading it, so without a cap a 64 MiB frame of nested headers could reserve hundreds of GiB of address
space (mostly untouched zero pages, but a strict overcommit policy would refuse it). Arrays travel as
bytes, so no openpi frame comes near this."""
_MAX_DTYPE_CHARS = 16  # numeric dtype spellings are short: "<f4", "float32", "longdouble" (10)
_MAX_NDIM = 32  # numpy 1.x's limit; a longer shape is refused before numpy sees it


class FrameError(VlasteerError, ValueError):
    """A frame that is not well-formed msgpack-numpy, or carries a non-numeric array."""


@dataclass(frozen=True)
class WireLimits:
    """Limits on what one request may carry, enforced before any work is done on it.

    The defaults are far above what a robot sends (a pi0.5-DROID frame is ~0.3 MB, a prompt ~100
    characters) and low enough that one client cannot stall or bloat the server for the others.
    """

    max_frame_mb: float = 64.0
    """Largest binary frame accepted, in MiB; a bigger one is closed with code 1009 before it is read."""
    max_prompt_chars: int = 2000
    """Longest ``prompt`` accepted, in characters (pi0.5 reads 200 tokens; a long prompt stalls the batch)."""
    tracebacks: bool = True
    """Send the full traceback in the error frame, as openpi does; off sends only the error line
    (``--wire.no-tracebacks``), for servers reachable beyond loopback."""

    def __post_init__(self) -> None:
        if not self.max_frame_mb > 0 or not math.isfinite(self.max_frame_mb):
            raise ConfigError(f"max_frame_mb must be a positive number of MiB, got {self.max_frame_mb}")
        if self.max_prompt_chars < 1:
            raise ConfigError(f"max_prompt_chars must be at least 1, got {self.max_prompt_chars}")

    @property
    def max_frame_bytes(self) -> int:
        return int(self.max_frame_mb * 2**20)


# -- the codec -------------------------------------------------------------------------------


def _dtype(spec: Any) -> np.dtype:
    if isinstance(spec, bytes):
        spec = spec.decode("ascii", "replace")
    if not isinstance(spec, str) or len(spec) > _MAX_DTYPE_CHARS:
        raise FrameError(f"array dtype must be a short string such as '<f4', got {str(spec)[:40]!r}")
    try:
        dtype = np.dtype(spec)
    except (TypeError, ValueError):
        raise FrameError(f"array dtype {spec!r} is not a numpy dtype") from None
    if dtype.kind not in NUMERIC_KINDS:
        raise FrameError(
            f"array dtype {spec!r} (kind {dtype.kind!r}) is not allowed; send bool, int, uint or float arrays"
        )
    return dtype


def _ndarray(obj: dict) -> np.ndarray:
    dtype = _dtype(obj.get(b"dtype"))
    data = obj.get(b"data")
    shape = obj.get(b"shape")
    if not isinstance(data, bytes):
        raise FrameError(f"array data must be msgpack bin bytes, got {type(data).__name__}")
    if (
        not isinstance(shape, (list, tuple))
        or len(shape) > _MAX_NDIM
        or not all(type(n) is int and n >= 0 for n in shape)
    ):
        raise FrameError(
            f"array shape must be a list of at most {_MAX_NDIM} non-negative ints, got {shape!r}"
        )
    needed = math.prod(shape) * dtype.itemsize
    if needed != len(data):
        raise FrameError(
            f"array of dtype {dtype.str} and shape {tuple(shape)} needs {needed} bytes; its data has {len(data)}"
        )
    # A read-only view of the frame's bytes, as openpi builds it: nothing is copied.
    return np.ndarray(buffer=data, dtype=dtype, shape=shape)


_SCALAR_TYPES = {"b": (bool,), "i": (int,), "u": (int,), "f": (float, int)}


def _npgeneric(obj: dict) -> np.generic:
    dtype = _dtype(obj.get(b"dtype"))
    data = obj.get(b"data")
    if type(data) not in _SCALAR_TYPES[dtype.kind]:
        raise FrameError(
            f"a {dtype.str} scalar needs a Python {_SCALAR_TYPES[dtype.kind][0].__name__}, got {type(data).__name__}"
        )
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        if not info.min <= data <= info.max:
            raise FrameError(f"{data} is out of range for a {dtype.str} scalar")
    try:
        return dtype.type(data)
    except (OverflowError, ValueError) as err:
        raise FrameError(f"cannot make a {dtype.str} scalar from {data!r}: {err}") from None


def _decode_hook(obj: dict) -> Any:
    # Same key tests and precedence as openpi's unpack_array.
    if b"__ndarray__" in obj:
        return _ndarray(obj)
    if b"__npgeneric__" in obj:
        return _npgeneric(obj)
    return obj


def _encode_hook(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in NUMERIC_KINDS:
        raise FrameError(f"cannot send a {obj.dtype} array; only bool, int, uint and float travel")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpackb(data: bytes) -> Any:
    """One msgpack-numpy frame -> its value; ``FrameError`` if it is malformed or not numeric."""
    try:
        return msgpack.unpackb(
            data, object_hook=_decode_hook, max_array_len=MAX_CONTAINER_LEN, max_map_len=MAX_CONTAINER_LEN
        )
    except FrameError:
        raise
    except Exception as err:  # msgpack's own errors are a zoo (ValueError, ExtraData, StackError, ...)
        raise FrameError(f"frame is not msgpack: {type(err).__name__}: {err}") from None


def packb(obj: Any) -> bytes:
    """A value -> one msgpack-numpy frame, byte for byte as ``openpi_client.msgpack_numpy.packb``."""
    return msgpack.packb(obj, default=_encode_hook)


def check_finite(request: dict[str, Any]) -> None:
    """Raise ``FrameError`` naming the first float array or scalar with a NaN or an infinity."""
    for key, value in request.items():
        if isinstance(value, (np.ndarray, np.generic, float)) and not isinstance(value, bool):
            array = np.asarray(value)
            if array.dtype.kind == "f" and not np.isfinite(array).all():
                raise FrameError(f"{key!r} has NaN or infinite values; send finite numbers")


def check_prompt(request: dict[str, Any], limits: WireLimits) -> None:
    """Raise ``FrameError`` if the request's ``prompt`` is longer than the limit."""
    prompt = request.get("prompt")
    if isinstance(prompt, str) and len(prompt) > limits.max_prompt_chars:
        raise FrameError(
            f"prompt has {len(prompt)} characters; the limit is {limits.max_prompt_chars} (--wire.max-prompt-chars)"
        )


def auth_header(api_key: str | None) -> dict[str, str] | None:
    """The optional header a client sends; None when no key is configured."""
    return {"Authorization": f"Api-Key {api_key}"} if api_key else None


def ws_url(address: str) -> str:
    """Normalise ``host``, ``host:port``, ``ws://host:port`` or ``http://host:port`` to a ws(s) URL."""
    if not isinstance(address, str) or not address.strip():
        raise ConfigError("server url is empty; pass e.g. ws://127.0.0.1:8000 or 127.0.0.1:8000")
    address = address.strip()
    if "://" not in address:
        address = "ws://" + address
    parts = urllib.parse.urlsplit(address)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None:
        raise ConfigError(
            f"server url {address!r} has scheme {parts.scheme!r}; use ws://, wss://, http:// or https://"
        )
    if not parts.hostname:
        raise ConfigError(f"server url {address!r} has no host; pass e.g. ws://127.0.0.1:8000")
    try:
        port = parts.port or DEFAULT_PORT
    except ValueError as err:
        raise ConfigError(f"server url {address!r} has a bad port: {err}") from None
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    return f"{scheme}://{host}:{port}{parts.path.rstrip('/')}"


def health_url(address: str) -> str:
    """The http(s) URL of ``/healthz`` for a server address."""
    parts = urllib.parse.urlsplit(ws_url(address))
    scheme = "https" if parts.scheme == "wss" else "http"
    return f"{scheme}://{parts.netloc}{HEALTH_PATH}"


def check_health(address: str, timeout_s: float = 2.0) -> bool:
    """True if ``GET /healthz`` answers 200 within ``timeout_s``; False if the server is unreachable."""
    # No proxy: a corporate HTTP_PROXY must not intercept a loopback or LAN policy server.
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(health_url(address), timeout=timeout_s) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False
