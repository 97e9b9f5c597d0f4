"""Serve any ``vlasteer.vla.VLA`` over the openpi websocket protocol (see ``protocol.py``).

Any openpi client, the official ``openpi_client.websocket_client_policy.WebsocketClientPolicy``
included, can drive it. Differences from openpi's ``WebsocketPolicyServer``, all additive:

- binds 127.0.0.1 by default and can require ``Authorization: Api-Key <key>`` (401 otherwise;
  ``/healthz`` stays open so that load balancers can probe it);
- **hostile input is refused early** (``WireLimits``): frames over ``max_frame_mb`` are closed
  before they are read, the codec refuses non-numeric arrays before building them, and each request
  is validated on its own (prompt type and length, seed range, finite floats) before it can join a
  batch, so a bad request fails alone with a clear error and never slows its neighbours;
- **micro-batching**: openpi clients send one observation per request, but our VLAs are batched.
  Requests that arrive within ``batch_wait_ms`` of each other (typically from one client's pool
  of connections, or from many env workers) are stacked into one ``VLA.infer`` call of up to
  ``max_batch`` rows. The window closes early once every open connection has a request queued,
  so a single connection (the official client) never waits. Each reply still carries its own row.
  Requests whose arrays differ in shape are batched separately. If a batched call raises, each of
  its requests is retried alone, so one request the VLA cannot use cannot fail its neighbours;
- a VLA output that is not finite is a ``VLAError`` for that row, never a reply;
- an optional integer ``noise_seed`` in a request is passed to the VLA as that row's seed, which
  makes sampling over the wire reproducible (openpi servers ignore the key's absence);
- control messages (``{"__ctrl__": "episode_start", ...}``, sent by some openpi forks' clients) are
  acknowledged with ``{"__ack__": ...}``; the VLA is stateless across episodes, so nothing else happens;
- an exception answers that one connection with a text frame carrying the traceback (or only its
  last line, with ``WireLimits(tracebacks=False)``), then a close with code 1011 (the protocol);
  the server keeps serving every other connection.

Run it in a background thread (``start()``/``stop()``, or ``with PolicyServer(...) as server:``),
or blocking with ``serve_forever()`` (what ``vlasteer serve-vla`` does).
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import queue
import threading
import time
from dataclasses import dataclass
from dataclasses import field
from typing import Any

import numpy as np
import websockets
import websockets.sync.server

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLA
from vlasteer.vla import VLAError
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.ws_server import WebsocketServer

logger = logging.getLogger(__name__)

_INT64 = np.iinfo(np.int64)


class RequestError(VlasteerError):
    """A request the server cannot use (not msgpack, not a dict, no prompt, over a limit, not finite)."""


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
    """One binary frame -> the request dict it carries (numeric arrays only; see ``protocol.unpackb``)."""
    if isinstance(message, str):
        raise RequestError("expected a binary msgpack frame, got a text frame")
    try:
        request = protocol.unpackb(message)
    except protocol.FrameError as err:
        raise RequestError(f"request is not msgpack-numpy: {err}") from None
    if not isinstance(request, dict):
        raise RequestError(f"request must be a msgpack dict, got {type(request).__name__}")
    return request


def decode_request(
    request: dict[str, Any], limits: protocol.WireLimits | None = None
) -> tuple[dict[str, np.ndarray], str, int | None]:
    """A request dict -> (observation with a batch axis of 1, prompt, noise seed or None).

    Everything that can be checked on one row is checked here, before the row can join a batch.
    """
    limits = limits or protocol.WireLimits()
    prompt = request.get("prompt")
    if not isinstance(prompt, str):
        raise RequestError(f"request needs a string 'prompt'; it has keys {sorted(map(str, request))[:20]}")
    seed = request.get(protocol.SEED_KEY)
    if seed is not None:
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
            raise RequestError(f"'noise_seed' must be an integer, got {type(seed).__name__}")
        if not _INT64.min <= int(seed) <= _INT64.max:
            raise RequestError(f"'noise_seed' must fit in int64 [-2**63, 2**63 - 1], got {int(seed)}")
    try:
        protocol.check_prompt(request, limits)
        protocol.check_finite(request)
    except protocol.FrameError as err:
        raise RequestError(str(err)) from None
    observation = {}
    for key, value in request.items():
        if key in ("prompt", protocol.SEED_KEY):
            continue
        # Anything but numbers (strings, lists, nested maps) is ignored, never copied.
        if isinstance(value, (np.ndarray, np.generic, int, float)):
            observation[str(key)] = np.asarray(value)[None]  # a view: nothing is copied yet
    if not observation:
        raise RequestError(f"request has no observation arrays; it has keys {sorted(map(str, request))[:20]}")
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
            if len(group) == 1:  # the row's arrays are already (1, ...) views: no copy
                observation = group[0].observation
            else:
                observation = {
                    k: np.concatenate([p.observation[k] for p in group]) for k in group[0].observation
                }
            seeds = (
                None
                if group[0].noise_seed is None
                else np.array([p.noise_seed for p in group], dtype=np.int64)
            )
            actions = np.asarray(self._vla.infer(observation, [p.prompt for p in group], seeds))
            if actions.ndim != 3 or actions.shape[0] != len(group) or actions.dtype.kind not in "iuf":
                raise VLAError(
                    f"the served VLA returned {actions.dtype} actions of shape {actions.shape} for "
                    f"{len(group)} observations; VLA.infer must return numbers of shape (B, H, A)"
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
        finite = np.isfinite(actions).all(axis=(1, 2))
        for row, ok, pending in zip(actions, finite, group, strict=True):
            if not ok:  # a robot must never receive NaN: the VLA failed on this row
                pending.future.set_exception(
                    VLAError(
                        "the served VLA returned NaN or infinite actions for this request; "
                        "check the observation's values (are they in the range the VLA was trained on?)"
                    )
                )
                continue
            pending.future.set_result(
                _Result(row, infer_ms, (started - pending.enqueued) * 1000.0, len(group))
            )


class PolicyServer(WebsocketServer):
    """Serves ``vla`` on ``ws://host:port``; ``port=0`` picks a free port (read ``.port`` after ``start``)."""

    kind = "openpi-server"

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
        limits: protocol.WireLimits | None = None,
    ) -> None:
        if max_batch < 1:
            raise ConfigError(f"max_batch must be at least 1, got {max_batch}")
        if batch_wait_ms < 0:
            raise ConfigError(f"batch_wait_ms must be >= 0, got {batch_wait_ms}")
        if not isinstance(vla, VLA):
            raise ConfigError(
                f"{type(vla).__name__} is not a VLA: it needs a `metadata` property and `infer`"
            )
        super().__init__(host, port, api_key=api_key, limits=limits)
        self._vla = vla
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
        self._batcher: _Batcher | None = None
        self._count_lock = threading.Lock()

    @property
    def batch_sizes(self) -> list[int]:
        """Rows in each ``VLA.infer`` call so far (how well micro-batching is working)."""
        return list(self._batcher.batch_sizes) if self._batcher else []

    def _on_start(self) -> None:
        self._batcher = _Batcher(self._vla, self._max_batch, self._batch_wait_ms)
        self._batcher.start()
        logger.info("serving %s", type(self._vla).__name__)

    def _on_stop(self) -> None:
        if self._batcher is not None:
            self._batcher.stop()
            self._batcher = None

    # -- protocol ----------------------------------------------------------------------------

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
        except Exception as err:
            if isinstance(err, RequestError):  # the client's mistake: one line in our log is enough
                logger.warning("bad request from %s: %s; sent the error and closed", peer, err)
            else:
                logger.exception("error while serving %s; sent the error and closed that connection", peer)
            self.send_error(connection, self.error_text(err))
        finally:
            if batcher is not None:
                with self._count_lock:
                    batcher.active_connections -= 1

    def _answer(self, message: bytes | str) -> dict[str, Any]:
        started = time.perf_counter()
        request = parse_frame(message)
        if protocol.CONTROL_KEY in request:
            # Episode markers some openpi forks' clients send; there is no per-episode state here.
            return {"__ack__": str(request[protocol.CONTROL_KEY])[:100]}
        observation, prompt, seed = decode_request(request, self.limits)
        batcher = self._batcher
        if batcher is None:
            raise RuntimeError("server is shutting down")
        future = batcher.submit(_Pending(observation, prompt, seed))
        while True:  # poll, so that stop() is never held up by a request stuck in a hung VLA
            try:
                result: _Result = future.result(timeout=0.2)
                break
            except concurrent.futures.TimeoutError:
                if self.closing or batcher.stopping:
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
