"""A ``vlasteer.vla.VLA`` backed by any openpi policy server (pi0.5-LIBERO, pi0.5-DROID, ``serve-vla``).

Why not the official ``openpi_client.websocket_client_policy.WebsocketClientPolicy``? It has no
timeouts: it waits forever for a reply that never comes, openpi's repository version retries a
refused connection every 5 s forever (the PyPI 0.1.2 release raises at once instead), and it raises
bare exceptions. A rollout engine must record
such a fault as an infrastructure error and move on, so this client bounds every wait:

- ``connect_timeout_s`` for the TCP/websocket handshake and the metadata frame;
- ``request_timeout_s`` for each reply;
- ``max_reconnects`` attempts with exponential backoff when a connection drops or is refused.

Every fault (server down, died mid-episode, timeout, text error frame, malformed reply, NaN
actions, a shape that disagrees with the metadata) raises ``vlasteer.vla.VLAError`` whose message
names the cause and the fix.

openpi servers are unbatched: one observation per request. For B observations the client sends B
requests concurrently over a pool of ``num_connections`` websockets and stacks the replies to
(B, H, A). Against ``vlasteer serve-vla`` those concurrent requests are micro-batched again on
the server side.

H and A come from the server: its metadata (``action_horizon``, ``action_dim``) when it states
them (ours does), otherwise one probe request with the adapter's ``make_example()`` observation
(openpi's pi0.5 servers send no action shape in their metadata). They are never hard-coded.

The config is ``OpenPIClientConfig`` in ``client_config.py``; one websocket of the pool, with its
bounded reconnects and the checks on each reply, is ``_Connection`` in ``connection.py``.
"""

from __future__ import annotations

import concurrent.futures
import queue
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLAError
from vlasteer.vla import VLAMetadata
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.adapters import ObservationAdapter
from vlasteer.vlas.openpi.adapters import get_adapter
from vlasteer.vlas.openpi.client_config import OpenPIClientConfig
from vlasteer.vlas.openpi.connection import _Connection
from vlasteer.vlas.openpi.request_parts import Request
from vlasteer.vlas.openpi.request_parts import batch_size_of

_PROBE_PROMPT = "do nothing"


class _AbortedError(Exception):
    """A batch's request skipped because another request of the same batch already failed."""


class OpenPIVLA:
    """Any openpi policy server as a batched ``VLA``; see the module docstring."""

    def __init__(
        self, config: OpenPIClientConfig | None = None, *, adapter: ObservationAdapter | None = None
    ) -> None:
        self.config = config or OpenPIClientConfig()
        self.url = protocol.ws_url(self.config.url)
        self.adapter: ObservationAdapter = adapter or get_adapter(self.config.adapter)
        self.closed = False
        self._slots: queue.Queue[_Connection] = queue.Queue()
        self._connections = [_Connection(self) for _ in range(self.config.num_connections)]
        for connection in self._connections:
            self._slots.put(connection)
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._metadata: VLAMetadata | None = None
        self._accepts_seeds: bool | None = None
        self.last_timings: list[dict[str, Any]] = []
        """Per row of the last ``infer``: ``client_ms`` (round trip) and the server's timing dicts."""

    # -- metadata ----------------------------------------------------------------------------

    @property
    def server_metadata(self) -> dict[str, Any]:
        """The dict the server sent on connect (connects if needed)."""
        connection = self._slots.get()
        try:
            connection.ensure_open()
            assert connection.metadata is not None
            return dict(connection.metadata)
        finally:
            self._slots.put(connection)

    @property
    def metadata(self) -> VLAMetadata:
        with self._lock:
            if self._metadata is None:
                self._metadata = self._read_metadata()
            return self._metadata

    def _read_metadata(self) -> VLAMetadata:
        server = self.server_metadata
        horizon, dim = server.get("action_horizon"), server.get("action_dim")
        if not (isinstance(horizon, int) and isinstance(dim, int)):
            # openpi's pi0.5 servers do not state the action shape: ask once with a fake observation.
            example = self.adapter.make_example(1, seed=0)
            (request,) = self.adapter.to_requests(example, [_PROBE_PROMPT])
            try:
                horizon, dim = self._send(request)["actions"].shape
            except VLAError as err:
                raise VLAError(
                    f"the server at {self.url} states no action_horizon/action_dim in its metadata, and a probe "
                    f"request built from the {self.adapter.name} adapter's make_example() failed; is this the right "
                    f"adapter for this server? {err}"
                ) from err
        replan = self.config.replan_steps or server.get("replan_steps") or self.adapter.default_replan_steps
        if not isinstance(replan, int):
            raise ConfigError(
                f"the server at {self.url} states no replan_steps and the {self.adapter.name} adapter has no default; "
                "set replan_steps in the client config"
            )
        if replan > horizon:
            raise ConfigError(
                f"replan_steps={replan} is more than the server's action horizon H={horizon}; set replan_steps <= {horizon}"
            )
        return VLAMetadata(action_horizon=int(horizon), action_dim=int(dim), replan_steps=int(replan))

    def _sends_seeds(self) -> bool:
        if self.config.send_noise_seeds is not None:
            return self.config.send_noise_seeds
        if self._accepts_seeds is None:
            self._accepts_seeds = bool(self.server_metadata.get(protocol.SEED_CAPABILITY, False))
        return self._accepts_seeds

    def require(self, action_dim: int | None = None) -> VLAMetadata:
        """Up-front check before a long run: ``/healthz`` answers, the metadata (or a probe) gives the
        action shape, and A matches the environment's ``action_dim`` when given. Raises ``VLAError``."""
        if not protocol.check_health(self.url, timeout_s=self.config.connect_timeout_s):
            raise VLAError(
                f"no openpi server answers {protocol.health_url(self.url)}; start it (openpi: "
                "`uv run scripts/serve_policy.py --env LIBERO`, ours: `vlasteer serve-vla`) or fix the url"
            )
        meta = self.metadata
        if action_dim is not None and meta.action_dim != action_dim:
            raise VLAError(
                f"the server at {self.url} returns actions of dimension A={meta.action_dim}, but the environment "
                f"takes {action_dim}; is this the right model for this environment?"
            )
        return meta

    # -- inference ---------------------------------------------------------------------------

    def _send(self, request: Request, abort: threading.Event | None = None) -> dict[str, Any]:
        if self.closed:
            raise VLAError("this OpenPIVLA client is closed; create a new one")
        payload = protocol.packb(request)
        connection = self._slots.get()
        try:
            # Once one request of a batch has failed the batch is lost: do not spend a full
            # reconnect cycle on each of the others (B/N cycles in a row against a dead server).
            if abort is not None and abort.is_set():
                raise _AbortedError
            started = time.perf_counter()
            reply = connection.request(payload)
            reply["client_ms"] = (time.perf_counter() - started) * 1000.0
            return reply
        except BaseException:
            if abort is not None:
                abort.set()
            raise
        finally:
            self._slots.put(connection)

    def infer(
        self,
        observations: Observation,
        prompts: Sequence[str],
        noise_seeds: np.ndarray | None = None,
    ) -> np.ndarray:
        """Action chunks (B, H, A) float32 for B observations, one request each, sent concurrently."""
        meta = self.metadata
        batch = batch_size_of(observations, prompts)
        seeds = None
        if noise_seeds is not None and self._sends_seeds():
            seeds = np.asarray(noise_seeds, dtype=np.int64).reshape(-1)
            if len(seeds) != batch:
                raise VlasteerError(
                    f"got {len(seeds)} noise seeds for {batch} observations; pass one per row"
                )

        def ask(i: int, abort: threading.Event | None = None) -> dict[str, Any]:
            # The adapter runs per row inside the pool: image resizing releases the GIL, so rows
            # are prepared in parallel and overlap with other rows' network waits.
            row = {key: value[i : i + 1] for key, value in observations.items()}
            (request,) = self.adapter.to_requests(row, [prompts[i]])
            if seeds is not None:
                request[protocol.SEED_KEY] = int(seeds[i])
            return self._send(request, abort)

        if batch == 1:
            replies = [ask(0)]
        else:
            with self._lock:
                if self._pool is None:
                    self._pool = concurrent.futures.ThreadPoolExecutor(
                        max_workers=self.config.num_connections, thread_name_prefix="vlasteer-openpi-client"
                    )
            abort = threading.Event()
            futures = [self._pool.submit(ask, i, abort) for i in range(batch)]
            # Every future ends (each wait is bounded), so collecting all of them cannot hang.
            errors = [f.exception() for f in futures]
            failed = [e for e in errors if e is not None and not isinstance(e, _AbortedError)]
            if failed:
                first = failed[0]
                if isinstance(first, VlasteerError):
                    raise first  # bad input (an adapter's message), not an infrastructure fault
                if not isinstance(first, VLAError):
                    raise VLAError(
                        f"request to {self.url} failed: {type(first).__name__}: {first}"
                    ) from first
                if len(failed) > 1:
                    raise VLAError(f"{len(failed)} of {batch} requests failed; the first: {first}") from first
                raise first
            replies = [f.result() for f in futures]
        actions = [reply["actions"] for reply in replies]
        expected = (meta.action_horizon, meta.action_dim)
        for i, chunk in enumerate(actions):
            if chunk.shape != expected:
                raise VLAError(
                    f"openpi server at {self.url} sent actions of shape {chunk.shape} for row {i}, but its action "
                    f"shape is (H, A) = {expected}; the server changed model or is misconfigured"
                )
        self.last_timings = [
            {k: reply[k] for k in ("client_ms", "server_timing", "policy_timing") if k in reply}
            for reply in replies
        ]
        return np.stack(actions)

    # -- lifecycle ---------------------------------------------------------------------------

    def close(self) -> None:
        """Close every connection; the client cannot be used afterwards."""
        self.closed = True
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        for connection in self._connections:
            connection.close()

    def __reduce__(self) -> tuple:
        # Sockets and threads do not travel: a pickled client (sent to a Ray or process-pool
        # worker) arrives as a fresh, unconnected client with the same config and adapter.
        return (OpenPIVLA, (self.config,), {"adapter": self.adapter})

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.adapter = state["adapter"]

    def __enter__(self) -> OpenPIVLA:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connect(url: str, adapter: str = "libero", **overrides: Any) -> OpenPIVLA:
    """Shorthand: ``connect("ws://gpu-box:8000", "libero", api_key=...)``; overrides are config fields."""
    return OpenPIVLA(OpenPIClientConfig(url=url, adapter=adapter, **overrides))
