"""The steering proxy under hostile input: no leaked upstreams, a text frame on every error it closes
for, finite actions only, and a hung upstream answered with 503 before the client's own timeout."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
import websockets
import websockets.sync.client
import websockets.sync.server
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from steer_fakes import EchoPromptVLA
from steer_fakes import FakeLFP
from steer_fakes import libero_request

from vlasteer.deploy.proxy import SteeringProxy
from vlasteer.deploy.proxy_config import ProxyConfig
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.protocol import WireLimits
from vlasteer.vlas.openpi.server import PolicyServer

pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"
)


@pytest.fixture
def upstream():
    vla = EchoPromptVLA()
    with PolicyServer(vla, port=0) as server:
        server.vla = vla
        yield server


def _proxy(upstream_url: str, tmp_path, **kw) -> SteeringProxy:
    cfg = ProxyConfig(
        upstream=upstream_url, port=0, steering="steer_fakes:make_steering", log=tmp_path / "l", **kw
    )
    return SteeringProxy(cfg, FakeLFP(), lambda observations, tasks: [True] * len(tasks)).start()


def _answer(proxy: SteeringProxy, frame: bytes | str) -> str | bytes:
    with websockets.sync.client.connect(proxy.url, **protocol.SOCKET_OPTIONS) as ws:
        ws.recv(timeout=5)
        ws.send(frame)
        return ws.recv(timeout=10)


def test_plain_http_requests_open_no_upstream_connection(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path)
    try:
        for _ in range(30):  # a port scanner, a browser, a misconfigured health check
            with pytest.raises(urllib.error.HTTPError) as info:
                urllib.request.urlopen(proxy.url.replace("ws://", "http://") + "/", timeout=5)
            assert info.value.code == 426  # Upgrade Required
        time.sleep(0.5)
        assert proxy.pending_upstreams == 0
        assert upstream._batcher.active_connections == 0  # nothing reached the upstream's handler
        client = WebsocketClientPolicy(host=proxy.url)
        assert np.asarray(client.infer(libero_request("go"))["actions"]).shape == (10, 7)
    finally:
        proxy.stop()


EVIL = {b"__ndarray__": True, b"data": b"A" * 8, b"dtype": "|O", b"shape": [1]}
BAD = {
    "object state": (libero_request("go") | {"observation/state": EVIL}, "(kind 'O') is not allowed"),
    "garbage": (b"\xc1\xc1 not msgpack", "not msgpack"),
    "NaN state": (
        libero_request("go") | {"observation/state": np.full(8, np.nan, np.float32)},
        "NaN or infinite",
    ),
    "long prompt": (libero_request("x" * 5000), "5000 characters; the limit is 2000"),
    "not a dict": ([1, 2], "must be a msgpack dict"),
    "text": ("hello", "binary msgpack frame"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_requests_get_a_text_frame_and_never_reach_the_upstream(upstream, tmp_path, case):
    value, message = BAD[case]
    frame = (
        value if isinstance(value, (bytes, str)) else msgpack.packb(value, default=msgpack_numpy.pack_array)
    )
    proxy = _proxy(upstream.url, tmp_path)
    try:
        text = _answer(proxy, frame)
        assert isinstance(text, str)
        assert text.startswith("vlasteer proxy: bad request")
        assert message in text
        assert upstream.vla.prompts_seen == []
    finally:
        proxy.stop()


def test_non_finite_upstream_actions_never_reach_the_robot(tmp_path):
    def nan_upstream(connection) -> None:  # an openpi server that is not hardened: NaN in, NaN out
        connection.send(protocol.packb({"action_horizon": 10, "action_dim": 7, "replan_steps": 5}))
        with contextlib.suppress(websockets.ConnectionClosed):
            while connection.recv():
                connection.send(protocol.packb({"actions": np.full((10, 7), np.nan, np.float32)}))

    server = websockets.sync.server.serve(nan_upstream, "127.0.0.1", 0, **protocol.SOCKET_OPTIONS)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    proxy = _proxy(f"ws://127.0.0.1:{server.socket.getsockname()[1]}", tmp_path)
    try:
        client = WebsocketClientPolicy(host=proxy.url)
        with pytest.raises(RuntimeError, match="upstream reply is unusable: its actions have NaN"):
            client.infer(libero_request("go"))
    finally:
        proxy.stop()
        server.shutdown()


def test_a_hung_upstream_is_a_503_before_the_client_gives_up(tmp_path):
    assert ProxyConfig(steering="m:f").connect_timeout_s < 10.0  # openpi's client waits 10 s
    with socket.socket() as hung:  # accepts TCP, never answers the websocket handshake
        hung.bind(("127.0.0.1", 0))
        hung.listen(8)
        proxy = _proxy(f"ws://127.0.0.1:{hung.getsockname()[1]}", tmp_path, connect_timeout_s=1.0)
        try:
            started = time.monotonic()
            with pytest.raises(websockets.InvalidStatus) as info:
                WebsocketClientPolicy(host=proxy.url)
            assert info.value.response.status_code == 503
            assert time.monotonic() - started < 5.0
            del info
        finally:
            proxy.stop()


def test_limits_and_one_line_errors_are_configurable(upstream, tmp_path):
    proxy = _proxy(upstream.url, tmp_path, wire=WireLimits(max_prompt_chars=10, tracebacks=False))
    try:
        text = _answer(proxy, msgpack_numpy.packb(libero_request("x" * 11)))
        assert (
            text
            == "vlasteer proxy: bad request: prompt has 11 characters; the limit is 10 (--wire.max-prompt-chars)"
        )
    finally:
        proxy.stop()
