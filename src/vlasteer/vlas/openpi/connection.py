"""One websocket of ``OpenPIVLA``'s pool: connect with bounded, backed-off retries, send, and check each reply.

Every wait is bounded (``connect_timeout_s``, ``request_timeout_s``, ``max_reconnects``; see
``client.py``'s docstring for why), and every fault raises ``vlasteer.vla.VLAError`` naming its
cause. ``_decode_reply`` treats each reply as hostile input: anything but a msgpack-numpy dict with a
finite, numeric (H, A) ``actions`` chunk is a ``VLAError``. The client that owns the connections is
``client.py``; its config, ``OpenPIClientConfig``, is ``client_config.py``.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import time
from typing import Any
from typing import Protocol

import numpy as np
import websockets
import websockets.sync.client

from vlasteer.vla import VLAError
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.client_config import OpenPIClientConfig

# The client's logger name, as before the split, so operators filter one name for the client.
logger = logging.getLogger("vlasteer.vlas.openpi.client")


def connect_options() -> dict[str, Any]:
    """Keyword arguments for ``websockets.sync.client.connect`` that only some websockets versions (>= 13
    supported) know; the steering proxy's upstream connection uses them too."""
    params = inspect.signature(websockets.sync.client.connect).parameters
    options: dict[str, Any] = {}
    if "proxy" in params:  # 15+: a loopback or LAN policy server must not go through HTTP_PROXY
        options["proxy"] = None
    if "legacy" in params:  # 17+: a plain connection object, without the deprecation warning
        options["legacy"] = True
    return options


_CONNECT_OPTIONS = connect_options()


class _Client(Protocol):
    """What a ``_Connection`` reads from the ``OpenPIVLA`` that owns it (``client.py``, not imported here)."""

    config: OpenPIClientConfig
    url: str
    closed: bool


class _Connection:
    """One websocket to the server, opened lazily and reopened after a drop."""

    def __init__(self, client: _Client) -> None:
        self._client = client
        self.ws: websockets.sync.client.ClientConnection | None = None
        self.metadata: dict[str, Any] | None = None

    def close(self) -> None:
        ws, self.ws = self.ws, None
        if ws is not None:
            # Closing a dead socket must never mask the fault we report.
            with contextlib.suppress(Exception):
                ws.close()

    def _open_once(self) -> None:
        cfg = self._client.config
        ws = websockets.sync.client.connect(
            self._client.url,
            additional_headers=protocol.auth_header(cfg.api_key),
            open_timeout=cfg.connect_timeout_s,
            close_timeout=1.0,
            **_CONNECT_OPTIONS,
            **protocol.SOCKET_OPTIONS,
        )
        try:
            first = ws.recv(timeout=cfg.connect_timeout_s)
        except TimeoutError:
            ws.close()
            raise VLAError(
                f"openpi server at {self._client.url} accepted the connection but sent no metadata within "
                f"{cfg.connect_timeout_s} s (connect_timeout_s); is it an openpi policy server?"
            ) from None
        except websockets.ConnectionClosed as err:
            raise ConnectionError(f"closed before sending metadata ({err})") from None
        if isinstance(first, str):
            ws.close()
            raise VLAError(f"openpi server at {self._client.url} sent an error instead of metadata:\n{first}")
        try:
            metadata = protocol.unpackb(first)
        except Exception as err:
            ws.close()
            raise VLAError(
                f"openpi server at {self._client.url} sent metadata that is not msgpack-numpy ({err})"
            ) from None
        if not isinstance(metadata, dict):
            ws.close()
            raise VLAError(
                f"openpi server at {self._client.url} sent metadata of type {type(metadata).__name__}; expected a dict"
            )
        self.ws, self.metadata = ws, metadata

    def ensure_open(self) -> None:
        """Connect, retrying with backoff; VLAError after ``1 + max_reconnects`` failed attempts."""
        if self.ws is not None:
            return
        cfg = self._client.config
        attempts = 1 + cfg.max_reconnects
        delay = cfg.reconnect_backoff_s
        last: Exception | None = None
        for attempt in range(attempts):
            if attempt:
                time.sleep(delay)
                delay *= 2
            try:
                self._open_once()
                return
            except websockets.InvalidStatus as err:
                status = err.response.status_code
                if status == 401:
                    raise VLAError(
                        f"openpi server at {self._client.url} rejected the API key (HTTP 401); "
                        "pass the server's key as api_key (--api-key)"
                    ) from None
                last = err
            except (OSError, websockets.InvalidHandshake, ConnectionError) as err:
                last = err
            if self._client.closed:
                break
        raise VLAError(
            f"cannot reach openpi server at {self._client.url} after {attempts} attempt(s): "
            f"{type(last).__name__}: {last}. Is the server running? Check with `curl {protocol.health_url(self._client.url)}`."
        )

    def request(self, payload: bytes) -> dict[str, Any]:
        """Send one packed observation and return the decoded reply dict."""
        cfg = self._client.config
        for attempt in range(1 + cfg.max_reconnects):
            self.ensure_open()
            assert self.ws is not None
            try:
                self.ws.send(payload)
                reply = self.ws.recv(timeout=cfg.request_timeout_s)
            except TimeoutError:
                # The late reply would be read as the answer to the next request: drop the socket.
                self.close()
                raise VLAError(
                    f"openpi server at {self._client.url} sent no reply within {cfg.request_timeout_s} s "
                    "(request_timeout_s); it is hung or overloaded"
                ) from None
            except websockets.ConnectionClosed as err:
                text = _pending_text(self.ws)
                self.close()
                if text is not None:
                    raise VLAError(f"openpi server at {self._client.url} raised an error:\n{text}") from None
                if attempt == cfg.max_reconnects:
                    raise VLAError(
                        f"openpi server at {self._client.url} closed the connection during a request ({err}) "
                        f"and {cfg.max_reconnects} reconnect(s) did not get an answer"
                    ) from None
                logger.warning("openpi server closed the connection (%s); reconnecting", err)
                continue
            if isinstance(reply, str):
                self.close()  # the protocol: a text frame is a traceback, and a close follows
                raise VLAError(f"openpi server at {self._client.url} raised an error:\n{reply}")
            return _decode_reply(reply, self._client.url)
        raise AssertionError("unreachable")


def _pending_text(ws: Any) -> str | None:
    """A traceback frame that arrived just before the close, if one is still buffered."""
    try:
        message = ws.recv(timeout=0)
    except Exception:
        return None
    return message if isinstance(message, str) else None


def _decode_reply(reply: bytes, url: str) -> dict[str, Any]:
    try:
        result = protocol.unpackb(reply)
    except Exception as err:
        raise VLAError(f"openpi server at {url} sent a reply that is not msgpack-numpy ({err})") from None
    if not isinstance(result, dict):
        raise VLAError(
            f"openpi server at {url} sent a reply of type {type(result).__name__}; expected a dict with 'actions'"
        )
    if "actions" not in result:
        raise VLAError(
            f"openpi server at {url} sent a reply without 'actions'; its keys are {sorted(map(str, result))}"
        )
    try:
        actions = np.asarray(result["actions"], dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise VLAError(f"openpi server at {url} sent 'actions' that are not a numeric array: {err}") from None
    if actions.ndim != 2 or 0 in actions.shape:
        raise VLAError(
            f"openpi server at {url} sent 'actions' of shape {actions.shape}; expected an (H, A) chunk"
        )
    if not np.isfinite(actions).all():
        raise VLAError(
            f"openpi server at {url} sent non-finite actions (NaN or inf) in a {actions.shape} chunk"
        )
    result["actions"] = actions
    return result
