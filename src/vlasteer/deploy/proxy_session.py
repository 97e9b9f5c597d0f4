"""One proxy client connection: read a request, steer its prompt, relay it upstream, log and reply.

Episode boundaries (the explicit field or control message, a new connection, a prompt change) and
the reply's timing fields are decided here; the server in ``proxy.py`` owns the sockets' lifecycle.
"""

from __future__ import annotations

import logging
import time
from typing import Any
from typing import Protocol

import numpy as np
import websockets

from vlasteer.deploy.jsonl_log import JsonlLog
from vlasteer.deploy.lfp_view import lfp_view
from vlasteer.deploy.proxy_config import ProxyConfig
from vlasteer.deploy.steering import Steerer
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.server import RequestError
from vlasteer.vlas.openpi.server import parse_frame

# The server's logger name, so operators filter one name for the whole proxy.
logger = logging.getLogger("vlasteer.deploy.proxy")

EPISODE_START_KEY = "vlasteer/episode_start"
"""Request field that marks the first request of an episode (stripped before forwarding)."""
TIMING_KEY = "proxy_timing"


class ProxyHost(Protocol):
    """What a session needs of the server that accepted it (``proxy.SteeringProxy``)."""

    config: ProxyConfig
    limits: protocol.WireLimits
    log: JsonlLog
    upstream_url: str

    def send_error(self, connection: Any, text: str) -> None: ...


class Session:
    """One client connection: its own upstream connection and its own episode state (slot 0)."""

    def __init__(self, proxy: ProxyHost, cid: int, client: Any, upstream: Any, steerer: Steerer) -> None:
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
                check_reply(result)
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


def check_reply(result: Any) -> None:
    """A robot must never receive NaN actions, whatever the upstream sent."""
    actions = result.get("actions") if isinstance(result, dict) else None
    if isinstance(actions, np.ndarray) and actions.dtype.kind == "f" and not np.isfinite(actions).all():
        raise protocol.FrameError("its actions have NaN or infinite values")
