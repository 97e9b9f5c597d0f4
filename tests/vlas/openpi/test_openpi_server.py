"""Our openpi-protocol server, driven by the official client from the PyPI package openpi-client."""

from __future__ import annotations

import concurrent.futures
import contextlib
import http
import threading
import time
import urllib.request

import numpy as np
import pytest
import websockets
import websockets.sync.client
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from openpi_fakes import A
from openpi_fakes import FakeVLA
from openpi_fakes import H
from openpi_fakes import h
from openpi_fakes import tabletop_obs

from vlasteer.vlas.openpi import PolicyServer
from vlasteer.vlas.openpi import check_health
from vlasteer.vlas.openpi import protocol

# openpi-client 0.1.2 calls websockets' connect() the pre-17 way; that is its business, not ours.
pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"
)


def _request(i: int = 0, prompt: str = "pick up the cube") -> dict:
    obs = tabletop_obs(i + 1)
    return {key: value[i] for key, value in obs.items()} | {"prompt": prompt}


def test_official_client_round_trip():
    vla = FakeVLA()
    with PolicyServer(vla, port=0) as server:
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        meta = client.get_server_metadata()
        assert (meta["action_horizon"], meta["action_dim"], meta["replan_steps"]) == (H, A, h)
        for i in range(3):
            reply = client.infer(_request(i))
            assert reply["actions"].shape == (H, A)
            assert reply["actions"].dtype == np.float32
            expected = vla.infer({"state": tabletop_obs(i + 1)["state"][i : i + 1]}, ["pick up the cube"])[0]
            np.testing.assert_allclose(reply["actions"], expected)
            assert reply["server_timing"]["infer_ms"] >= 0
            assert reply["policy_timing"]["infer_ms"] >= 0
        assert "prev_total_ms" in reply["server_timing"]  # like openpi: the previous cycle's total
        client._ws.close()


def test_healthz_answers_200_without_upgrade():
    with PolicyServer(FakeVLA(), port=0, api_key="secret") as server:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as response:
            assert response.status == http.HTTPStatus.OK
        assert check_health(server.url)
    assert not check_health(server.url, timeout_s=1.0), "a stopped server is not healthy"


def test_api_key_accepted_and_rejected():
    with PolicyServer(FakeVLA(), port=0, api_key="secret") as server:
        client = WebsocketClientPolicy("127.0.0.1", server.port, api_key="secret")
        assert client.infer(_request())["actions"].shape == (H, A)
        client._ws.close()
        for key in ("wrong", None):
            with pytest.raises(websockets.InvalidStatus) as info:
                WebsocketClientPolicy("127.0.0.1", server.port, api_key=key)
            assert info.value.response.status_code == 401


def test_infer_exception_sends_traceback_then_closes_and_server_keeps_serving():
    with PolicyServer(FakeVLA(fail_on="explode"), port=0) as server:
        bystander = WebsocketClientPolicy("127.0.0.1", server.port)
        victim = WebsocketClientPolicy("127.0.0.1", server.port)
        with pytest.raises(RuntimeError, match="fake model crash") as info:
            victim.infer(_request(prompt="explode"))
        assert "Traceback" in str(info.value)
        with pytest.raises(websockets.ConnectionClosed) as closed:
            victim._ws.recv(timeout=5)
        assert closed.value.rcvd.code == protocol.ERROR_CLOSE_CODE
        # Other connections, open before and opened after, are unaffected.
        assert bystander.infer(_request())["actions"].shape == (H, A)
        fresh = WebsocketClientPolicy("127.0.0.1", server.port)
        assert fresh.infer(_request())["actions"].shape == (H, A)
        bystander._ws.close()
        fresh._ws.close()


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (b"\xc1 not msgpack", "not msgpack"),
        (protocol.packb([1, 2, 3]), "must be a msgpack dict"),
        (protocol.packb({"state": np.zeros(4, np.float32)}), "string 'prompt'"),
        ("a text frame", "binary msgpack frame"),
    ],
)
def test_bad_requests_get_a_traceback_naming_the_problem(frame, message):
    with (
        PolicyServer(FakeVLA(), port=0) as server,
        websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS) as ws,
    ):
        ws.recv(timeout=5)  # metadata
        ws.send(frame)
        reply = ws.recv(timeout=5)
        assert isinstance(reply, str)
        assert message in reply


def test_concurrent_requests_are_micro_batched_and_each_gets_its_own_row():
    vla = FakeVLA(delay_s=0.02)  # a busy model lets the queue fill up while it works
    with PolicyServer(vla, port=0, batch_wait_ms=5.0) as server:
        clients = [WebsocketClientPolicy("127.0.0.1", server.port) for _ in range(6)]
        obs = tabletop_obs(6)

        def ask(i: int) -> np.ndarray:
            request = {k: v[i] for k, v in obs.items()} | {"prompt": "p" * i}
            return clients[i].infer(request)["actions"]

        with concurrent.futures.ThreadPoolExecutor(6) as pool:
            replies = list(pool.map(ask, range(6)))
        expected = vla.infer(obs, ["p" * i for i in range(6)])
        np.testing.assert_allclose(np.stack(replies), expected)
        assert max(server.batch_sizes) > 1, f"no micro-batching happened: {server.batch_sizes}"
        for client in clients:
            client._ws.close()


def test_a_failing_request_does_not_fail_its_micro_batch_neighbours():
    vla = FakeVLA(fail_on="explode", delay_s=0.01)
    with PolicyServer(vla, port=0, batch_wait_ms=20.0) as server:
        good = WebsocketClientPolicy("127.0.0.1", server.port)
        bad = WebsocketClientPolicy("127.0.0.1", server.port)
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            ok = pool.submit(good.infer, _request(prompt="fine"))
            boom = pool.submit(bad.infer, _request(prompt="explode"))
            assert ok.result(timeout=10)["actions"].shape == (H, A)
            with pytest.raises(RuntimeError, match="fake model crash"):
                boom.result(timeout=10)
        good._ws.close()


def test_stop_closes_connections_and_frees_the_port():
    server = PolicyServer(FakeVLA(), port=0).start()
    client = WebsocketClientPolicy("127.0.0.1", server.port)
    port = server.port
    server.stop()
    with pytest.raises(websockets.ConnectionClosed):
        client.infer(_request())
    again = PolicyServer(FakeVLA(), port=port).start()  # the port is free again
    again.stop()


def test_stop_is_not_held_up_by_a_hung_vla():
    class HungVLA(FakeVLA):
        def infer(self, observations, prompts, noise_seeds=None):
            release.wait(timeout=20)
            return super().infer(observations, prompts, noise_seeds)

    release = threading.Event()
    server = PolicyServer(HungVLA(), port=0).start()
    try:
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        pending = threading.Thread(target=lambda: _swallow(client.infer, _request()), daemon=True)
        pending.start()
        time.sleep(0.3)  # the request is now stuck inside infer
        started = time.monotonic()
        server.stop()
        assert time.monotonic() - started < 5.0
    finally:
        release.set()
        server.stop()


def _swallow(fn, *args):
    # The hung request's connection is closed under it; that is the point.
    with contextlib.suppress(Exception):
        fn(*args)


def test_episode_control_messages_are_acknowledged():
    # Some openpi forks' clients bracket episodes with {"__ctrl__": ...}; they must not break the connection.
    with (
        PolicyServer(FakeVLA(), port=0) as server,
        websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS) as ws,
    ):
        ws.recv(timeout=5)  # metadata
        ws.send(protocol.packb({"__ctrl__": "episode_start", "__task__": "t", "__episode_id__": 0}))
        assert protocol.unpackb(ws.recv(timeout=5)) == {"__ack__": "episode_start"}
        ws.send(protocol.packb(_request()))
        assert protocol.unpackb(ws.recv(timeout=5))["actions"].shape == (H, A)
