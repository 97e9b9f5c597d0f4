"""The websocket server base of ``serve-vla`` and the steering proxy: bind, serve, stop, and refuse.

``WebsocketServer`` owns what both servers share: the lifecycle (``start()``/``stop()`` in a
background thread, ``serve_forever()`` blocking until Ctrl-C, ``with server:``), the listening
options that bound what one client can send (``WireLimits``), the API-key check (timing-safe;
``/healthz`` stays open so load balancers can probe it), and the openpi error reply (a text frame,
then a close with code 1011). A subclass implements ``_handle(connection)`` and may extend
``_process_request``, ``_health``, ``_on_start`` and ``_on_stop``.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import logging
import threading
import traceback
from collections.abc import Callable
from typing import Any
from typing import TypeVar

import websockets
import websockets.sync.server

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vlas.openpi import protocol

logger = logging.getLogger(__name__)

Self = TypeVar("Self", bound="WebsocketServer")

# Frames a connection may buffer before websockets stops reading its socket. openpi clients wait
# for each reply, so two is plenty, and a client pipelining big frames holds at most this many.
_MAX_QUEUE = 2


class WebsocketServer:
    """Serves openpi-protocol websockets on ``ws://host:port``; ``port=0`` picks a free port."""

    kind = "server"
    """Names this server in thread names and errors."""

    def __init__(
        self,
        host: str,
        port: int,
        *,
        api_key: str | None = None,
        limits: protocol.WireLimits | None = None,
    ) -> None:
        if not 0 <= port <= 65535:
            raise ConfigError(f"port must be between 0 and 65535, got {port}")
        self.host = host
        self.limits = limits or protocol.WireLimits()
        self._requested_port = port
        self._api_key = api_key or None
        self._server: websockets.sync.server.Server | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()

    # -- what a subclass provides ----------------------------------------------------------------

    def _handle(self, connection: websockets.sync.server.ServerConnection) -> None:
        raise NotImplementedError

    def _health(self, connection: Any) -> Any:
        """The ``/healthz`` response."""
        return connection.respond(http.HTTPStatus.OK, "OK\n")

    def _on_start(self) -> None:
        """Runs before the port is bound."""

    def _on_stop(self) -> None:
        """Runs after the listener and every connection are closed (and when binding failed)."""

    # -- lifecycle -----------------------------------------------------------------------------

    @property
    def port(self) -> int:
        if self._server is None:
            return self._requested_port
        return int(self._server.socket.getsockname()[1])

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def closing(self) -> bool:
        """True once ``stop()`` began; long waits in handlers poll it."""
        return self._closing.is_set()

    def _bind(self) -> None:
        if self._server is not None:
            raise VlasteerError(f"this {self.kind} is already running; stop() it first")
        self._closing.clear()
        self._on_start()
        try:
            self._server = websockets.sync.server.serve(
                self._handle,
                self.host,
                self._requested_port,
                process_request=self._process_request,
                process_response=self._process_response,
                close_timeout=1.0,  # a refused or dying client must not hold up shutdown
                **{
                    **protocol.SOCKET_OPTIONS,
                    "max_size": self.limits.max_frame_bytes,
                    "max_queue": _MAX_QUEUE,
                },
            )
        except OSError as err:
            self._on_stop()
            raise VlasteerError(
                f"cannot listen on {self.host}:{self._requested_port}: {err.strerror or err}. "
                "Is another server on that port? Pass --port or stop the other one."
            ) from None
        logger.info("%s listening on %s", self.kind, self.url)

    def start(self: Self) -> Self:
        """Listen and serve in a background thread; returns once the port is bound."""
        self._bind()
        assert self._server is not None
        self._thread = threading.Thread(
            target=self._server.serve_forever, name=f"vlasteer-{self.kind}", daemon=True
        )
        self._thread.start()
        return self

    def serve_forever(self: Self, on_ready: Callable[[Self], None] | None = None) -> None:
        """Listen and serve in this thread until Ctrl-C (or ``stop()`` from another thread).

        ``on_ready(server)`` runs once the port is bound (``port=0`` is resolved by then).
        """
        self._bind()
        assert self._server is not None
        try:
            if on_ready is not None:
                on_ready(self)
            self._server.serve_forever()
        except KeyboardInterrupt:
            logger.info("interrupted; shutting down")
        finally:
            self.stop()

    def stop(self) -> None:
        """Close the listening socket and every connection, then the subclass's resources."""
        self._closing.set()
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)
        self._thread = None
        self._on_stop()

    def __enter__(self: Self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the handshake -------------------------------------------------------------------------

    def _process_request(self, connection: Any, request: Any) -> Any:
        if request.path == protocol.HEALTH_PATH:
            return self._health(connection)
        if self._api_key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self._api_key}".encode()):
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    "missing or wrong API key: send 'Authorization: Api-Key <key>'\n",
                )
        return None

    def _process_response(self, connection: Any, request: Any, response: Any) -> None:
        """Called with every handshake response, 101 or not; returns None to send it as it is."""
        return

    # -- errors --------------------------------------------------------------------------------

    def error_text(self, err: BaseException) -> str:
        """The error frame's text: the traceback (openpi's way) or, with ``--wire.no-tracebacks``, one line."""
        if self.limits.tracebacks:
            return "".join(traceback.format_exception(type(err), err, err.__traceback__))
        return f"{type(err).__name__}: {err}"

    def send_error(self, connection: Any, text: str) -> None:
        """The openpi way: a text frame with the cause, then a close with code 1011."""
        with contextlib.suppress(websockets.ConnectionClosed, OSError, RuntimeError):
            connection.send(text)
            connection.close(code=protocol.ERROR_CLOSE_CODE, reason="error; cause in previous frame")
