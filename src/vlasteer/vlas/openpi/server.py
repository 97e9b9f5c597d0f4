"""Serve any ``vlasteer.vla.VLA`` over the openpi websocket protocol (see ``protocol.py``).

Any openpi client, the official ``openpi_client.websocket_client_policy.WebsocketClientPolicy``
included, can drive it. Differences from openpi's ``WebsocketPolicyServer``, all additive:

- binds 127.0.0.1 by default and can require ``Authorization: Api-Key <key>`` (401 otherwise;
  ``/healthz`` stays open so that load balancers can probe it);
- **micro-batching**: openpi clients send one observation per request, but our VLAs are batched.
  Requests that arrive within ``batch_wait_ms`` of each other (typically from one client's pool
  of connections, or from many env workers) are stacked into one ``VLA.infer`` call of up to
  ``max_batch`` rows. The window closes early once every open connection has a request queued,
  so a single connection (the official client) never waits. Each reply still carries its own row. Requests whose arrays differ in shape
  are batched separately. If a batched call raises, each of its requests is retried alone, so one
  bad request cannot fail its neighbours;
- an optional integer ``noise_seed`` in a request is passed to the VLA as that row's seed, which
  makes sampling over the wire reproducible (openpi servers ignore the key's absence);
- control messages (``{"__ctrl__": "episode_start", ...}``, sent by some openpi forks' clients) are
  acknowledged with ``{"__ack__": ...}``; the VLA is stateless across episodes, so nothing else happens;
- an exception answers that one connection with a text frame carrying the traceback, then a
  close with code 1011 (the protocol); the server keeps serving every other connection.

Run it in a background thread (``start()``/``stop()``, or ``with PolicyServer(...) as server:``),
or blocking with ``serve_forever()`` (what ``vlasteer serve-vla`` does).
"""

from __future__ import annotations

import collections
import concurrent.futures
import hmac
import http
import logging
import queue
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field
from typing import Any

import numpy as np
import websockets
import websockets.sync.server

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLA
from vlasteer.vlas.openpi import protocol

logger = logging.getLogger(__name__)


class RequestError(VlasteerError):
    """A request the server cannot use (not msgpack, not a dict, no prompt)."""


@dataclass
class _Pending:
    observation: dict[str, np.ndarray]
    prompt: str
    noise_seed: int | None
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)
    enqueued: float = field(default_factory=time.perf_counter)

    def signature(self) -> tuple:
        arrays = tuple(sorted((k, v.shape, v.dtype.str) for k, v in self.observation.items()))
        return (arrays, self.noise_seed is None)


@dataclass(frozen=True)
class _Result:
    actions: np.ndarray  # (H, A)
    infer_ms: float  # the batched VLA call this row came from
    queue_ms: float
    batch_size: int


def parse_frame(message: bytes | str) -> dict[str, Any]:
    """One binary frame -> the request dict it carries."""
    if isinstance(message, str):
        raise RequestError("expected a binary msgpack frame, got a text frame")
    try:
        request = protocol.unpackb(message)
    except Exception as err:
        raise RequestError(f"request is not msgpack-numpy: {type(err).__name__}: {err}") from None
    if not isinstance(request, dict):
        raise RequestError(f"request must be a msgpack dict, got {type(request).__name__}")
    return request


def decode_request(request: dict[str, Any]) -> tuple[dict[str, np.ndarray], str, int | None]:
    """A request dict -> (observation with a batch axis of 1, prompt, noise seed or None)."""
    prompt = request.get("prompt")
    if not isinstance(prompt, str):
        raise RequestError(f"request needs a string 'prompt'; it has keys {sorted(map(str, request))}")
    seed = request.get(protocol.SEED_KEY)
    if seed is not None and not isinstance(seed, (int, np.integer)):
        raise RequestError(f"'noise_seed' must be an integer, got {type(seed).__name__}")
    observation = {}
    for key, value in request.items():
        if key in ("prompt", protocol.SEED_KEY):
            continue
        if isinstance(value, (np.ndarray, np.generic, int, float)):
            observation[str(key)] = np.asarray(value)[None]
    if not observation:
        raise RequestError(f"request has no observation arrays; it has keys {sorted(map(str, request))}")
    return observation, prompt, None if seed is None else int(seed)


class _Batcher:
    """One worker thread that owns the VLA: drains the queue into micro-batches and runs ``infer``."""

    def __init__(self, vla: VLA, max_batch: int, batch_wait_ms: float) -> None:
        self._vla = vla
        self._max_batch = max_batch
        self._wait_s = batch_wait_ms / 1000.0
        self._queue: queue.Queue[_Pending] = queue.Queue()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="vlasteer-openpi-batcher", daemon=True)
        # Rows per VLA call, for tests and benchmarks; bounded so a long-running server does not grow.
        self.batch_sizes: collections.deque[int] = collections.deque(maxlen=100_000)
        # Kept by the server's handlers: no more requests than this can join one batch.
        self.active_connections = 0

    def start(self) -> None:
        self._thread.start()

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    def stop(self) -> None:
        self._stopping.set()
        # A hung VLA call cannot be interrupted; the thread is a daemon, so do not wait on it for long.
        self._thread.join(timeout=2.0)
        while True:  # nothing may wait forever on a request that will never run
            try:
                self._queue.get_nowait().future.set_exception(RuntimeError("server is shutting down"))
            except queue.Empty:
                break

    def submit(self, pending: _Pending) -> concurrent.futures.Future:
        if self._stopping.is_set():
            raise RuntimeError("server is shutting down")
        self._queue.put(pending)
        return pending.future

    def _collect(self) -> list[_Pending]:
        try:
            batch = [self._queue.get(timeout=0.1)]
        except queue.Empty:
            return []
        deadline = time.perf_counter() + self._wait_s
        # Wait only while another connection could still join: a lone client never pays the window.
        while len(batch) < min(self._max_batch, max(1, self.active_connections)):
            remaining = deadline - time.perf_counter()
            try:
                batch.append(
                    self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
                )
            except queue.Empty:
                break
        return batch

    def _run(self) -> None:
        while not self._stopping.is_set():
            batch = self._collect()
            try:
                groups: dict[tuple, list[_Pending]] = {}
                for pending in batch:
                    groups.setdefault(pending.signature(), []).append(pending)
                for group in groups.values():
                    self._infer(group)
            except Exception as err:  # this thread must outlive any one batch, or every handler would hang
                for pending in batch:
                    if not pending.future.done():
                        pending.future.set_exception(err)

    def _infer(self, group: list[_Pending]) -> None:
        started = time.perf_counter()
        try:
            observation = {k: np.concatenate([p.observation[k] for p in group]) for k in group[0].observation}
            seeds = (
                None
                if group[0].noise_seed is None
                else np.array([p.noise_seed for p in group], dtype=np.int64)
            )
            actions = np.asarray(self._vla.infer(observation, [p.prompt for p in group], seeds))
            if actions.ndim != 3 or actions.shape[0] != len(group):
                raise RuntimeError(
                    f"the served VLA returned actions of shape {actions.shape} for {len(group)} observations; "
                    "VLA.infer must return (B, H, A)"
                )
        except Exception as err:
            if len(group) > 1:  # isolate the bad request: its neighbours deserve their answers
                for pending in group:
                    self._infer([pending])
                return
            group[0].future.set_exception(err)
            return
        infer_ms = (time.perf_counter() - started) * 1000.0
        self.batch_sizes.append(len(group))
        for row, pending in zip(actions, group, strict=True):
            pending.future.set_result(
                _Result(row, infer_ms, (started - pending.enqueued) * 1000.0, len(group))
            )


class PolicyServer:
    """Serves ``vla`` on ``ws://host:port``; ``port=0`` picks a free port (read ``.port`` after ``start``)."""

    def __init__(
        self,
        vla: VLA,
        host: str = "127.0.0.1",
        port: int = protocol.DEFAULT_PORT,
        *,
        api_key: str | None = None,
        max_batch: int = 32,
        batch_wait_ms: float = 1.0,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        if max_batch < 1:
            raise ConfigError(f"max_batch must be at least 1, got {max_batch}")
        if batch_wait_ms < 0:
            raise ConfigError(f"batch_wait_ms must be >= 0, got {batch_wait_ms}")
        if not 0 <= port <= 65535:
            raise ConfigError(f"port must be between 0 and 65535, got {port}")
        if not isinstance(vla, VLA):
            raise ConfigError(
                f"{type(vla).__name__} is not a VLA: it needs a `metadata` property and `infer`"
            )
        self._vla = vla
        self._host = host
        self._requested_port = port
        self._api_key = api_key or None
        self._max_batch = max_batch
        self._batch_wait_ms = batch_wait_ms
        meta = vla.metadata
        self.metadata: dict[str, Any] = {
            "action_horizon": meta.action_horizon,
            "action_dim": meta.action_dim,
            "replan_steps": meta.replan_steps,
            "server": "vlasteer",
            "needs_api_key": self._api_key is not None,
            protocol.SEED_CAPABILITY: True,
            **(metadata or {}),
        }
        self._server: websockets.sync.server.Server | None = None
        self._batcher: _Batcher | None = None
        self._thread: threading.Thread | None = None
        self._count_lock = threading.Lock()
        self._closing = threading.Event()

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def port(self) -> int:
        if self._server is None:
            return self._requested_port
        return int(self._server.socket.getsockname()[1])

    @property
    def url(self) -> str:
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"ws://{host}:{self.port}"

    @property
    def batch_sizes(self) -> list[int]:
        """Rows in each ``VLA.infer`` call so far (how well micro-batching is working)."""
        return list(self._batcher.batch_sizes) if self._batcher else []

    def _bind(self) -> None:
        if self._server is not None:
            raise VlasteerError("this server is already running; stop() it first")
        self._closing.clear()
        self._batcher = _Batcher(self._vla, self._max_batch, self._batch_wait_ms)
        self._batcher.start()
        try:
            self._server = websockets.sync.server.serve(
                self._handle,
                self._host,
                self._requested_port,
                process_request=self._process_request,
                **protocol.SOCKET_OPTIONS,
            )
        except OSError as err:
            self._batcher.stop()
            self._batcher = None
            raise VlasteerError(
                f"cannot listen on {self._host}:{self._requested_port}: {err.strerror or err}. "
                "Is another server on that port? Pass --port or stop the other one."
            ) from None
        logger.info("serving %s on %s", type(self._vla).__name__, self.url)

    def start(self) -> PolicyServer:
        """Listen and serve in a background thread; returns once the port is bound."""
        self._bind()
        assert self._server is not None
        self._thread = threading.Thread(
            target=self._server.serve_forever, name="vlasteer-openpi-server", daemon=True
        )
        self._thread.start()
        return self

    def serve_forever(self, on_ready: Callable[[PolicyServer], None] | None = None) -> None:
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
        """Close the listening socket and every connection, and stop the inference thread."""
        self._closing.set()
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)
        self._thread = None
        if self._batcher is not None:
            self._batcher.stop()
            self._batcher = None

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- protocol ----------------------------------------------------------------------------

    def _process_request(self, connection: Any, request: Any) -> Any:
        if request.path == protocol.HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._api_key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self._api_key}".encode()):
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    "missing or wrong API key: send 'Authorization: Api-Key <key>'\n",
                )
        return None

    def _handle(self, connection: websockets.sync.server.ServerConnection) -> None:
        peer = connection.remote_address
        logger.info("connection from %s opened", peer)
        prev_total_ms: float | None = None
        batcher = self._batcher
        if batcher is not None:
            with self._count_lock:
                batcher.active_connections += 1
        try:
            connection.send(protocol.packb(self.metadata))
            while True:
                message = connection.recv()
                started = time.perf_counter()
                reply = self._answer(message)
                if prev_total_ms is not None and "server_timing" in reply:
                    reply["server_timing"]["prev_total_ms"] = prev_total_ms
                connection.send(protocol.packb(reply))
                prev_total_ms = (time.perf_counter() - started) * 1000.0
        except websockets.ConnectionClosed:
            logger.info("connection from %s closed", peer)
        except Exception:
            logger.exception("error while serving %s; sent the traceback and closed that connection", peer)
            try:
                connection.send(traceback.format_exc())
                connection.close(
                    code=protocol.ERROR_CLOSE_CODE, reason="internal error; traceback in previous frame"
                )
            except websockets.ConnectionClosed:
                pass
        finally:
            if batcher is not None:
                with self._count_lock:
                    batcher.active_connections -= 1

    def _answer(self, message: bytes | str) -> dict[str, Any]:
        started = time.perf_counter()
        request = parse_frame(message)
        if protocol.CONTROL_KEY in request:
            # Episode markers some openpi forks' clients send; there is no per-episode state here.
            return {"__ack__": str(request[protocol.CONTROL_KEY])}
        observation, prompt, seed = decode_request(request)
        batcher = self._batcher
        if batcher is None:
            raise RuntimeError("server is shutting down")
        future = batcher.submit(_Pending(observation, prompt, seed))
        while True:  # poll, so that stop() is never held up by a request stuck in a hung VLA
            try:
                result: _Result = future.result(timeout=0.2)
                break
            except concurrent.futures.TimeoutError:
                if self._closing.is_set() or batcher.stopping:
                    raise RuntimeError("server is shutting down") from None
        return {
            "actions": np.ascontiguousarray(result.actions),
            "policy_timing": {"infer_ms": result.infer_ms},
            "server_timing": {
                "infer_ms": (time.perf_counter() - started) * 1000.0,
                "queue_ms": result.queue_ms,
                "batch_size": result.batch_size,
            },
        }
