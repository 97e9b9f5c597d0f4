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
"""

from __future__ import annotations

import contextlib
import http
import importlib
import inspect
import itertools
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any
from typing import Literal

import numpy as np
import websockets
import websockets.sync.client
import websockets.sync.server

from vlasteer.config import parse
from vlasteer.deploy.steering import SteerConfig
from vlasteer.deploy.steering import Steerer
from vlasteer.deploy.steering import always_steer
from vlasteer.deploy.steering import make_gate
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.rollouts.language_sources import Gate
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.server import RequestError
from vlasteer.vlas.openpi.server import parse_frame
from vlasteer.vlas.openpi.ws_server import WebsocketServer

logger = logging.getLogger(__name__)

EPISODE_START_KEY = "vlasteer/episode_start"
"""Request field that marks the first request of an episode (stripped before forwarding)."""
TIMING_KEY = "proxy_timing"
"""Reply field the proxy adds: its decision and timings in ms."""

# Where each openpi embodiment puts its images and state, mapped to what the LFP reads.
_LAYOUTS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("observation/image", "observation/wrist_image", ("observation/state",)),  # LIBERO
    (
        "observation/exterior_image_1_left",
        "observation/wrist_image_left",
        ("observation/joint_position", "observation/gripper_position"),
    ),  # DROID
    ("agent_image", "wrist_image", ("state",)),  # vlasteer serve-vla (tabletop)
)


def lfp_view(request: dict[str, Any]) -> dict[str, np.ndarray]:
    """One openpi request -> a batched (1, ...) observation for the LFP and the gate.

    Images arrive as the VLA sees them (openpi clients rotate LIBERO's renders before sending), so the
    LFP looks at the same picture. Known layouts (LIBERO, DROID, tabletop) are mapped to
    ``agent_image``, ``wrist_image`` and ``state``; every array is also passed under its own name.
    """
    out: dict[str, np.ndarray] = {}
    for key, value in request.items():
        if key != "prompt" and isinstance(value, np.ndarray):
            out[str(key)] = value[None]
    for image, wrist, state in _LAYOUTS:
        if image in request and wrist in request:
            out["agent_image"] = np.asarray(request[image])[None]
            out["wrist_image"] = np.asarray(request[wrist])[None]
            parts = [np.asarray(request[k], np.float32).reshape(-1) for k in state if k in request]
            if parts:
                out["state"] = np.concatenate(parts)[None]
            break
    return out


@dataclass(frozen=True)
class ProxyConfig:
    """Where the proxy listens, where it forwards, and how it steers."""

    upstream: str = "ws://127.0.0.1:8001"
    """The openpi policy server to forward to (``ws://host:port``, ``host:port`` or ``http://host:port``)."""
    host: str = "127.0.0.1"
    """Interface to bind; 0.0.0.0 exposes the proxy to the network (use an API key then)."""
    port: int = protocol.DEFAULT_PORT
    """Port robot clients connect to (openpi's default, 8000); 0 picks a free one."""
    api_key: str | None = None
    """Require ``Authorization: Api-Key <key>`` from clients; defaults to $VLASTEER_API_KEY when set."""
    upstream_api_key: str | None = None
    """Key sent to the upstream server, if it requires one."""
    run: Path | None = None
    """A pipeline run directory: its π^RFT (checkpoints/rft), head (head/head.pt) and q̂ (threshold.json, CP)."""
    steering: str | None = None
    """``module:factory`` returning (lfp, gate); gate None means always steer. Replaces run/lfp/head/threshold."""
    lfp: Path | None = None
    """A saved LFP directory (``language_policy.load``)."""
    head: Path | None = None
    """A saved improvement head (``MLPImprovementHead.save``); needed by RFT and CP."""
    variant: Literal["NR", "RFT", "CP"] = "CP"
    """NR never refuses; RFT steers iff ψ ≥ 0; CP iff ψ ≥ q̂ from ``threshold``. Ignored with ``steering``."""
    threshold: Path | None = None
    """The calibration JSON from ``vlasteer calibrate`` (CP)."""
    mode: Literal["sync", "async"] = "sync"
    """sync: each request waits for ℓ_t (within the budget); async: the LFP runs beside the loop, never waited on."""
    budget_ms: float = 300.0
    """Most time the gate plus the LFP may add to one request; past it the original prompt is forwarded."""
    new_episode_on_prompt_change: bool = True
    """Start a new episode when a connection's prompt changes (after the explicit field and new connections)."""
    log: Path | None = Path("vlasteer-proxy.jsonl")
    """Append one JSON line per request here (decision, ψ, prompts, fallbacks, timings); None disables."""
    connect_timeout_s: float = 5.0
    """Seconds to open the upstream connection and receive its metadata, in all. Keep it under the
    clients' own handshake timeout (10 s in openpi's client), so they see the proxy's 503, not a timeout."""
    request_timeout_s: float = 30.0
    """Seconds to wait for each upstream reply."""
    wire: protocol.WireLimits = field(default_factory=protocol.WireLimits)
    """Limits on what one client request may carry (frame size, prompt length) and the error detail sent."""

    def __post_init__(self) -> None:
        protocol.ws_url(self.upstream)
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be between 0 and 65535, got {self.port}")
        if not self.budget_ms > 0:
            raise ConfigError(f"budget_ms must be positive milliseconds, got {self.budget_ms}")
        for name in ("connect_timeout_s", "request_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive seconds, got {getattr(self, name)}")
        explicit = self.lfp is not None or self.head is not None or self.threshold is not None
        if sum([self.steering is not None, self.run is not None, explicit]) > 1:
            raise ConfigError("pass one of --run DIR, --steering module:factory or --lfp/--head/--threshold")
        if self.threshold is not None and self.variant != "CP":
            raise ConfigError(
                f"--threshold is only read by variant CP, but variant is {self.variant}; drop it or use CP"
            )
        if self.steering is not None and ":" not in self.steering:
            raise ConfigError(f"steering must be 'module:factory', got {self.steering!r}")
        if self.run is None and self.steering is None and self.lfp is None:
            raise ConfigError(
                "the proxy needs an LFP: --run DIR, --lfp DIR (with --head and, for CP, --threshold), "
                "or --steering module:factory"
            )

    def paths(self) -> tuple[Path | None, Path | None, Path | None]:
        """(lfp, head, threshold) paths: explicit, or the run directory's (layout of ``phases/rundir.py``)."""
        if self.run is None:
            return self.lfp, self.head, self.threshold
        lfp = self.run / "checkpoints" / "rft"
        head = self.run / "head" / "head.pt"
        threshold = self.run / "threshold.json" if self.variant == "CP" else None
        for what, path, stage in (("π^RFT", lfp, "rft"), ("improvement head", head, "fit-head")):
            if not path.exists():
                raise VlasteerError(
                    f"the run {self.run} has no {what} at {path}; run `vlasteer {stage} --run {self.run}`"
                )
        if threshold is not None and not threshold.exists():
            raise VlasteerError(
                f"the run {self.run} has no threshold at {threshold}; run `vlasteer calibrate --run {self.run}`"
            )
        return lfp, head, threshold

    def steer_config(self) -> SteerConfig:
        """The ``SteerConfig`` each connection's ``Steerer`` runs (fallbacks always on: never break the robot loop)."""
        factory = self.steering is not None
        threshold = self.run / "threshold.json" if self.run is not None else self.threshold
        return SteerConfig(
            variant="NR" if factory else self.variant,
            threshold=None if factory or self.variant != "CP" else threshold,
            mode=self.mode,
            budget_ms=self.budget_ms,
            fallback=True,
            new_episode_on_prompt_change=self.new_episode_on_prompt_change,
        )


def load_steering(config: ProxyConfig) -> tuple[Any, Gate]:
    """(lfp, gate) from ``config.steering`` (a factory) or from the saved LFP, head and threshold."""
    if config.steering is not None:
        module_name, _, attr = config.steering.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except ImportError as err:
            raise VlasteerError(
                f"cannot import {module_name!r} for --steering {config.steering}: {err}"
            ) from None
        except AttributeError:
            raise VlasteerError(
                f"module {module_name!r} has no {attr!r} (from --steering {config.steering})"
            ) from None
        out = factory()
        if not (isinstance(out, tuple) and len(out) == 2):
            raise VlasteerError(
                f"--steering {config.steering} must return (lfp, gate), got {type(out).__name__}"
            )
        lfp, gate = out
        if not callable(getattr(lfp, "generate", None)):
            raise VlasteerError(
                f"--steering {config.steering} returned an LFP without generate(observations, tasks)"
            )
        return lfp, gate if gate is not None else always_steer
    from vlasteer.language_policy import load

    lfp_path, head_path, _ = config.paths()
    lfp = load(lfp_path)
    head = None
    if head_path is not None:
        from vlasteer.improvement_head import MLPImprovementHead

        head = MLPImprovementHead.load(head_path)
    return lfp, make_gate(config.steer_config(), lfp, head)


class JsonlLog:
    """Appends one JSON object per line, thread-safe, flushed per line (a crash loses nothing written)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._file = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = path.open("a", encoding="utf-8")

    def write(self, entry: dict[str, Any]) -> None:
        if self._file is None:
            return
        line = json.dumps(entry, default=str, ensure_ascii=False)
        with self._lock:
            self._file.write(line + "\n")
            self._file.flush()

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


def _connect_options() -> dict[str, Any]:
    # Keyword arguments that only some websockets versions know (as in vlas/openpi/client.py).
    params = inspect.signature(websockets.sync.client.connect).parameters
    options: dict[str, Any] = {}
    if "proxy" in params:  # a loopback or LAN policy server must not go through HTTP_PROXY
        options["proxy"] = None
    if "legacy" in params:
        options["legacy"] = True
    return options


class _SerialGate:
    """One connection's view of the shared gate: calls are serialised, and ψ is kept per connection.

    ``ImprovementGate.last_scores`` lives on the shared object; without the lock, another connection's
    call could overwrite it between this connection's decision and the log line that reports its ψ.
    """

    def __init__(self, gate: Gate, lock: threading.Lock) -> None:
        self._gate = gate
        self._lock = lock
        self.last_scores: list[float] | None = None

    def __call__(self, observations: Any, tasks: Any) -> list[bool]:
        with self._lock:
            out = list(self._gate(observations, tasks))
            scores = getattr(self._gate, "last_scores", None)
            self.last_scores = None if scores is None else list(scores)
        return out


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
            lambda: Steerer(self._lfp, _SerialGate(self._gate, self._gate_lock), self._steer_config)
        )
        self.log = JsonlLog(config.log)
        # Upstreams opened during a handshake, until its handler takes them (or the handshake fails):
        # client connection -> (upstream ws, metadata frame, time opened).
        self._opened: dict[Any, tuple[Any, bytes, float]] = {}
        self._opened_lock = threading.Lock()
        self._ids = itertools.count(1)
        self._options = _connect_options()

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
        session = _Session(self, cid, connection, upstream, steerer)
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


class _Session:
    """One client connection: its own upstream connection and its own episode state (slot 0)."""

    def __init__(self, proxy: SteeringProxy, cid: int, client: Any, upstream: Any, steerer: Steerer) -> None:
        self.proxy = proxy
        self.cid = cid
        self.client = client
        self.upstream = upstream
        self.steerer = steerer
        self.start_next = True  # a new connection starts an episode

    def _fail(self, text: str) -> None:
        self.proxy.send_error(self.client, text)

    def serve(self) -> None:
        while True:
            message = self.client.recv()
            t0 = time.perf_counter()
            try:
                request = parse_frame(message)
                protocol.check_prompt(request, self.proxy.limits)
                protocol.check_finite(request)
            except (RequestError, protocol.FrameError) as err:
                logger.warning("connection %d: bad request: %s", self.cid, err)
                self._fail(f"vlasteer proxy: bad request: {err}")
                return
            if protocol.CONTROL_KEY in request:
                if str(request[protocol.CONTROL_KEY]) == "episode_start":
                    self.start_next = True
                self.client.send(protocol.packb({"__ack__": str(request[protocol.CONTROL_KEY])[:100]}))
                continue
            if not self._relay(request, t0):
                return

    def _relay(self, request: dict[str, Any], t0: float) -> bool:
        flag = request.pop(EPISODE_START_KEY, False)
        start = (isinstance(flag, (bool, int, np.bool_, np.integer)) and bool(flag)) or self.start_next
        self.start_next = False
        original = request.get("prompt")
        entry: dict[str, Any] = {"time": time.time(), "connection": self.cid}
        prompt = original
        reason = None
        if isinstance(original, str):
            try:
                prompt = self.steerer.rewrite(lfp_view(request), [original], [0], [start])[0]
            except Exception as err:  # never break the robot loop over steering
                prompt, reason = (
                    original,
                    f"steering failed, original prompt forwarded: {type(err).__name__}: {err}",
                )
                logger.warning("connection %d: %s", self.cid, reason)
            request["prompt"] = prompt
        else:
            reason = "request has no string 'prompt'; forwarded unchanged"
        rec = self.steerer.record(0)
        step = len(rec.prompts) - 1 if rec is not None and rec.prompts else None
        if rec is not None and step is not None:
            reason = reason or "; ".join(why for s, why in rec.fallbacks if s == step) or None
            if reason is not None:
                logger.warning("connection %d episode %d: %s", self.cid, rec.episode, reason)
        t1 = time.perf_counter()
        entry.update(
            episode=rec.episode if rec is not None else None,
            step=step,
            episode_start=step == 0 if step is not None else start,
            decision=rec.steer if rec is not None else None,
            psi=rec.psi if rec is not None else None,
            prompt_in=original,
            prompt_out=prompt,
            steered=prompt != original,
            fallback=reason,
            steer_ms=(t1 - t0) * 1e3,
        )
        try:
            self.upstream.send(protocol.packb(request))
            reply = self.upstream.recv(timeout=self.proxy.config.request_timeout_s)
        except TimeoutError:
            entry["error"] = f"upstream sent no reply within {self.proxy.config.request_timeout_s} s"
        except websockets.ConnectionClosed as err:
            entry["error"] = f"upstream closed the connection ({err})"
        else:
            if isinstance(reply, str):
                entry["error"] = "upstream raised an error"
                self.proxy.log.write(entry)
                self._fail(reply)  # relay the upstream's traceback as it is
                return False
            entry["upstream_ms"] = (time.perf_counter() - t1) * 1e3
            try:
                result = protocol.unpackb(reply)
                _check_reply(result)
            except protocol.FrameError as err:
                entry["error"] = f"upstream reply is unusable: {err}"
            else:
                if isinstance(result, dict):
                    entry["total_ms"] = (time.perf_counter() - t0) * 1e3
                    result[TIMING_KEY] = {
                        "steer_ms": entry["steer_ms"],
                        "upstream_ms": entry["upstream_ms"],
                        "total_ms": entry["total_ms"],
                        "steered": entry["steered"],
                        "decision": entry["decision"],
                    }
                    reply = protocol.packb(result)
                self.proxy.log.write(entry)
                self.client.send(reply)
                return True
        self.proxy.log.write(entry)
        self._fail(f"vlasteer proxy: {entry['error']} ({self.proxy.upstream_url})")
        return False


def _check_reply(result: Any) -> None:
    """A robot must never receive NaN actions, whatever the upstream sent."""
    actions = result.get("actions") if isinstance(result, dict) else None
    if isinstance(actions, np.ndarray) and actions.dtype.kind == "f" and not np.isfinite(actions).all():
        raise protocol.FrameError("its actions have NaN or infinite values")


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
