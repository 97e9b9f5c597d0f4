"""The server base shared by ``serve-vla`` and the proxy: lifecycle, refusals and the error frame."""

from __future__ import annotations

import pytest
import websockets
import websockets.sync.client
from openpi_fakes import FakeVLA

from vlasteer.errors import VlasteerError
from vlasteer.vlas.openpi import PolicyServer
from vlasteer.vlas.openpi import check_health
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.protocol import WireLimits
from vlasteer.vlas.openpi.ws_server import WebsocketServer


class _Echo(WebsocketServer):
    """The smallest subclass: echoes binary frames, answers text frames with the error frame."""

    kind = "echo"

    def __init__(self, **kw) -> None:
        super().__init__("127.0.0.1", 0, **kw)
        self.events: list[str] = []

    def _on_start(self) -> None:
        self.events.append("start")

    def _on_stop(self) -> None:
        self.events.append("stop")

    def _handle(self, connection) -> None:
        try:
            while True:
                message = connection.recv()
                if isinstance(message, str):
                    raise ValueError(f"no text please: {message}")
                connection.send(message)
        except websockets.ConnectionClosed:
            pass
        except Exception as err:
            self.send_error(connection, self.error_text(err))


def test_lifecycle_hooks_and_a_clear_error_when_the_port_is_taken():
    with _Echo() as server:
        assert check_health(server.url)
        with websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS) as ws:
            ws.send(b"ping")
            assert ws.recv(timeout=5) == b"ping"
        with pytest.raises(VlasteerError, match="already running"):
            server.start()
        taken = PolicyServer(FakeVLA(), port=server.port)
        with pytest.raises(VlasteerError, match=f"cannot listen on 127.0.0.1:{server.port}.*--port"):
            taken.start()
        assert taken._batcher is None  # the failed bind stopped the inference thread it had started
    assert server.events == ["start", "stop"]
    assert server.closing


@pytest.mark.parametrize(
    ("tracebacks", "expected"), [(True, "Traceback (most recent"), (False, "ValueError: no text")]
)
def test_error_frame_then_1011(tracebacks, expected):
    with (
        _Echo(limits=WireLimits(tracebacks=tracebacks)) as server,
        websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS) as ws,
    ):
        ws.send("hello")
        assert ws.recv(timeout=5).startswith(expected)
        with pytest.raises(websockets.ConnectionClosed):
            ws.recv(timeout=5)
        assert ws.protocol.close_rcvd.code == protocol.ERROR_CLOSE_CODE


def test_api_key_is_checked_but_healthz_stays_open():
    with _Echo(api_key="k") as server:
        assert check_health(server.url)
        with pytest.raises(websockets.InvalidStatus) as info:
            websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS)
        assert info.value.response.status_code == 401
        del info
        headers = protocol.auth_header("k")
        with websockets.sync.client.connect(
            server.url, additional_headers=headers, **protocol.SOCKET_OPTIONS
        ) as ws:
            ws.send(b"x")
            assert ws.recv(timeout=5) == b"x"
