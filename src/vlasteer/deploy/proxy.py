"""``vlasteer proxy``: the steering proxy, a drop-in between any openpi robot client and any openpi policy server.

    robot client (DROID main.py, LIBERO main.py)  ->  vlasteer proxy :8000  ->  openpi server :8001

    vlasteer proxy --upstream ws://gpu-box:8001 --lfp RUN/lfp --head RUN/head.pt --threshold RUN/threshold.json
    vlasteer proxy --upstream ws://127.0.0.1:8001 --steering mypkg.steer:make   # factory -> (lfp, gate)

It speaks the openpi protocol on both sides (``vlas/openpi/protocol.py``): on connect it opens its own
connection upstream and relays the upstream's metadata frame unchanged; for each request it reads the
observation, runs the gate at the start of each episode, rewrites ``prompt`` with the LFP's ℓ_t when the
episode is steered, forwards the request and returns the upstream's reply unchanged plus
``proxy_timing`` (ms: ``steer_ms``, ``upstream_ms``, ``total_ms``; and the decision).

Episode boundaries, in order of precedence:

1. an explicit field in the request, ``"vlasteer/episode_start": True`` (stripped before forwarding),
   or a control message ``{"__ctrl__": "episode_start"}`` (answered by the proxy, not forwarded);
2. a new connection (the first request on a connection starts an episode);
3. a heuristic, on by default: a prompt different from the running episode's instruction.

It never blocks or breaks the robot loop: when the gate or the LFP raises or overruns ``--budget-ms``,
the original prompt is forwarded and the reason logged. Only upstream faults reach the client, the
openpi way (a text frame with the cause, then a close): an unreachable upstream refuses the websocket
handshake with HTTP 503 and a message, and ``/healthz`` answers 503 while the upstream is down.

Operations: binds 127.0.0.1 unless told otherwise, accepts an API key (``Authorization: Api-Key``;
``/healthz`` stays open), and appends one JSON line per request to ``--log`` (decision, ψ, the prompt in
and out, fallback reason, timings). See ``docs/deployment.md``.

This file owns the server (handshake, upstream connections, lifecycle) and ``main``; beside it,
``proxy_config.py`` holds the config and the steering it loads, ``proxy_session.py`` one connection's
relay, ``lfp_view.py`` the observation mapping and ``jsonl_log.py`` the request log.
"""

from __future__ import annotations

import contextlib
import http
import itertools
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import websockets
import websockets.sync.client
import websockets.sync.server

from vlasteer.config import parse
from vlasteer.deploy.jsonl_log import JsonlLog
from vlasteer.deploy.proxy_config import ProxyConfig
from vlasteer.deploy.proxy_config import SerialGate
from vlasteer.deploy.proxy_config import load_steering
from vlasteer.deploy.proxy_session import Session
from vlasteer.deploy.steering import Steerer
from vlasteer.errors import VlasteerError
from vlasteer.rollouts.language_sources import Gate
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.connection import connect_options
from vlasteer.vlas.openpi.ws_server import WebsocketServer

logger = logging.getLogger(__name__)


class UpstreamError(VlasteerError):
    """The upstream policy server is unreachable, refused us, or sent something that is not openpi."""


class SteeringProxy(WebsocketServer):
    """The proxy server; ``start()``/``stop()`` in a background thread, or ``serve_forever()``."""

    kind = "proxy"

    def __init__(
        self,
        config: ProxyConfig,
        lfp: Any,
        gate: Gate,
        *,
        make_steerer: Callable[[], Steerer] | None = None,
    ) -> None:
        super().__init__(config.host, config.port, api_key=config.api_key, limits=config.wire)
        self.config = config
        self.upstream_url = protocol.ws_url(config.upstream)
        self._lfp = lfp
        self._gate = gate
        self._steer_config = config.steer_config()
        self._gate_lock = threading.Lock()
        self._make_steerer = make_steerer or (
            lambda: Steerer(self._lfp, SerialGate(self._gate, self._gate_lock), self._steer_config)
        )
        self.log = JsonlLog(config.log)
        # Upstreams opened during a handshake, until its handler takes them (or the handshake fails):
        # client connection -> (upstream ws, metadata frame, time opened).
        self._opened: dict[Any, tuple[Any, bytes, float]] = {}
        self._opened_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._options = connect_options()

    @property
    def pending_upstreams(self) -> int:
        """Upstream connections opened for handshakes that have not reached their handler yet."""
        with self._opened_lock:
            return len(self._opened)

    def _on_start(self) -> None:
        logger.info("steering proxy forwarding to %s", self.upstream_url)

    def _on_stop(self) -> None:
        with self._opened_lock:
            opened = list(self._opened.values())
            self._opened.clear()
        for ws, _, _ in opened:
            with contextlib.suppress(Exception):
                ws.close()
        self.log.close()

    # -- upstream ----------------------------------------------------------------------------

    def _open_upstream(self) -> tuple[Any, bytes]:
        cfg = self.config
        deadline = time.monotonic() + cfg.connect_timeout_s  # connect and metadata together
        try:
            ws = websockets.sync.client.connect(
                self.upstream_url,
                additional_headers=protocol.auth_header(cfg.upstream_api_key),
                open_timeout=cfg.connect_timeout_s,
                close_timeout=1.0,
                **self._options,
                **{**protocol.SOCKET_OPTIONS, "max_size": self.limits.max_frame_bytes},
            )
        except websockets.InvalidStatus as err:
            status = err.response.status_code
            hint = " (pass its key as --upstream-api-key)" if status == 401 else ""
            raise UpstreamError(
                f"upstream {self.upstream_url} refused the connection: HTTP {status}{hint}"
            ) from None
        except (OSError, websockets.InvalidHandshake, TimeoutError) as err:
            raise UpstreamError(
                f"upstream openpi server {self.upstream_url} is unreachable ({type(err).__name__}: {err}); "
                "start it or fix --upstream"
            ) from None
        try:
            metadata = ws.recv(timeout=max(0.0, deadline - time.monotonic()))
        except (TimeoutError, websockets.ConnectionClosed) as err:
            ws.close()
            raise UpstreamError(
                f"upstream {self.upstream_url} sent no metadata frame within {cfg.connect_timeout_s} s "
                f"({type(err).__name__})"
            ) from None
        if isinstance(metadata, str):
            ws.close()
            raise UpstreamError(
                f"upstream {self.upstream_url} sent an error instead of metadata:\n{metadata}"
            )
        return ws, metadata

    # -- the handshake -----------------------------------------------------------------------

    def _health(self, connection: Any) -> Any:
        if protocol.check_health(self.upstream_url, timeout_s=min(2.0, self.config.connect_timeout_s)):
            return connection.respond(http.HTTPStatus.OK, f"OK; upstream {self.upstream_url} healthy\n")
        return connection.respond(
            http.HTTPStatus.SERVICE_UNAVAILABLE,
            f"upstream {self.upstream_url} is not answering /healthz\n",
        )

    def _process_request(self, connection: Any, request: Any) -> Any:
        refused = super()._process_request(connection, request)
        if refused is not None:
            return refused
        # websockets checks the upgrade only after this hook: check it first, so that a plain HTTP
        # request (426/400) never opens an upstream connection.
        response = connection.protocol.accept(request)
        if response.status_code != http.HTTPStatus.SWITCHING_PROTOCOLS:
            return response
        self._close_stale_upstreams()
        # Open the upstream before accepting, so a dead upstream is a clear HTTP 503 at connect time.
        try:
            ws, metadata = self._open_upstream()
        except UpstreamError as err:
            logger.warning("refusing a client: %s", err)
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, f"{err}\n")
        with self._opened_lock:
            self._opened[connection] = (ws, metadata, time.monotonic())
        return response

    def _process_response(self, connection: Any, request: Any, response: Any) -> None:
        if response.status_code != http.HTTPStatus.SWITCHING_PROTOCOLS:  # no handler will take it
            self._close_upstream(connection)

    def _close_upstream(self, connection: Any) -> None:
        with self._opened_lock:
            opened = self._opened.pop(connection, None)
        if opened is not None:
            with contextlib.suppress(Exception):
                opened[0].close()

    def _close_stale_upstreams(self) -> None:
        # A client that vanishes between our 101 and its handler leaves its upstream here; websockets
        # gives up on a handshake after 10 s, so anything older was never taken.
        cutoff = time.monotonic() - 30.0
        with self._opened_lock:
            stale = [c for c, (_, _, opened_at) in self._opened.items() if opened_at < cutoff]
        for connection in stale:
            self._close_upstream(connection)

    def _handle(self, connection: websockets.sync.server.ServerConnection) -> None:
        with self._opened_lock:
            opened = self._opened.pop(connection, None)
        if opened is None:  # the handshake raced a shutdown
            self.send_error(
                connection, "vlasteer proxy: shutting down; no upstream connection for this client"
            )
            return
        upstream, metadata, _ = opened
        cid = next(self._ids)
        steerer = self._make_steerer()
        session = Session(self, cid, connection, upstream, steerer)
        logger.info("connection %d from %s opened", cid, connection.remote_address)
        try:
            connection.send(metadata)  # relayed byte for byte
            session.serve()
        except websockets.ConnectionClosed:
            logger.info("connection %d closed", cid)
        except Exception as err:  # whatever broke, the client gets the openpi error frame
            logger.exception("connection %d: error; sent it to the client and closed", cid)
            self.send_error(connection, f"vlasteer proxy: {self.error_text(err)}")
        finally:
            with contextlib.suppress(Exception):
                upstream.close()
            steerer.end_episode(0)
            steerer.close()


def main(argv: list[str] | None = None) -> int:
    cfg = parse(
        ProxyConfig, list(sys.argv[1:] if argv is None else argv), prog="vlasteer proxy", description=__doc__
    )
    if cfg.api_key is None and os.environ.get("VLASTEER_API_KEY"):
        import dataclasses

        cfg = dataclasses.replace(cfg, api_key=os.environ["VLASTEER_API_KEY"])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    lfp, gate = load_steering(cfg)
    if not protocol.check_health(cfg.upstream, timeout_s=cfg.connect_timeout_s):
        logger.warning(
            "upstream %s is not answering /healthz yet; clients are refused until it does", cfg.upstream
        )
    proxy = SteeringProxy(cfg, lfp, gate)

    def ready(p: SteeringProxy) -> None:
        print(f"vlasteer proxy: {p.url} -> {p.upstream_url} (log: {cfg.log})", flush=True)

    proxy.serve_forever(on_ready=ready)
    return 0
