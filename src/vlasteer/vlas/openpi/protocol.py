"""The openpi websocket protocol, in one place: what travels on the wire and how it is spelled.

1. The client opens a websocket (no compression, no size limit; default port 8000), optionally
   with the header ``Authorization: Api-Key <key>``.
2. The server sends a msgpack metadata dict first.
3. Each binary frame from the client is msgpack(observation dict); the reply is msgpack(result)
   with ``actions`` (H, A) and timing dicts (``server_timing``, ``policy_timing``, in ms).
4. Arrays travel as ``{__ndarray__: True, data, dtype, shape}``; the codec is the official one,
   ``openpi_client.msgpack_numpy``, so that we cannot drift from it.
5. An error is a text frame carrying the traceback, followed by a close (code 1011).
6. ``GET /healthz`` answers 200 without a websocket upgrade.

One extension, invisible to openpi: a server whose metadata has ``accepts_noise_seed: True``
(``vlasteer serve-vla``) takes an integer ``noise_seed`` per request, which makes sampling over
the wire reproducible. Clients send it only to such servers.
"""

from __future__ import annotations

import urllib.error
import urllib.parse
import urllib.request
from typing import Any

from openpi_client import msgpack_numpy

from vlasteer.errors import ConfigError

DEFAULT_PORT = 8000
HEALTH_PATH = "/healthz"
SEED_KEY = "noise_seed"  # optional request key: that row's VLA noise seed (our extension)
SEED_CAPABILITY = "accepts_noise_seed"  # metadata flag of servers that honour SEED_KEY
CONTROL_KEY = "__ctrl__"  # episode_start / episode_end markers from some openpi forks' clients
ERROR_CLOSE_CODE = 1011  # RFC 6455 "internal error", as openpi closes after a traceback frame
# websockets' own defaults (deflate, 1 MiB frames) would reject or slow openpi traffic.
SOCKET_OPTIONS: dict[str, Any] = {"compression": None, "max_size": None}

packb = msgpack_numpy.packb
unpackb = msgpack_numpy.unpackb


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
