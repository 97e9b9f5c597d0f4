"""``PolicyServer`` under hostile input: limits, per-row validation before batching, and finite actions only."""

from __future__ import annotations

import concurrent.futures

import msgpack
import numpy as np
import pytest
import websockets
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from openpi_fakes import A
from openpi_fakes import FakeVLA
from openpi_fakes import H
from openpi_fakes import tabletop_obs

from vlasteer.vlas.openpi import PolicyServer
from vlasteer.vlas.openpi import protocol
from vlasteer.vlas.openpi.protocol import WireLimits

pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"
)


def _request(i: int = 0, prompt: str = "pick up the cube", **extra) -> dict:
    obs = tabletop_obs(i + 1)
    return {key: value[i] for key, value in obs.items()} | {"prompt": prompt} | extra


def _nan_state() -> dict:
    request = _request()
    request["state"] = np.array([0.0, np.nan, 0.0, 0.0], np.float32)
    return request


def _raw(server: PolicyServer, frame: bytes | str, ws=None) -> str | bytes:
    """Send one frame (on ``ws``, or a fresh connection); the server's answer (text means an error)."""
    if ws is None:
        with websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS) as ws:
            ws.recv(timeout=5)
            return _raw(server, frame, ws)
    ws.send(frame)
    return ws.recv(timeout=10)


BAD_ROWS = {
    "seed past int64": (_request(noise_seed=2**64 - 1), "must fit in int64"),
    "NaN state": (_nan_state(), "'state' has NaN or infinite"),
    "prompt too long": (_request(prompt="x" * 2001), "2001 characters; the limit is 2000"),
    "bool seed": (_request(noise_seed=True), "'noise_seed' must be an integer"),
}


@pytest.mark.parametrize("case", BAD_ROWS)
def test_a_bad_row_fails_alone_before_it_joins_a_batch(case):
    bad, message = BAD_ROWS[case]
    vla = FakeVLA(delay_s=0.01)
    # A wide window, so that the good rows share a batch even on a loaded machine.
    with PolicyServer(vla, port=0, batch_wait_ms=300.0) as server:
        # The bad client connects first, so the server expects its row in the good rows' batch.
        ws = websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS)
        ws.recv(timeout=5)
        good = [WebsocketClientPolicy("127.0.0.1", server.port) for _ in range(4)]
        with concurrent.futures.ThreadPoolExecutor(5) as pool:
            refused = pool.submit(_raw, server, msgpack_numpy.packb(bad), ws)
            answers = [pool.submit(c.infer, _request(i, noise_seed=i)) for i, c in enumerate(good)]
            for answer in answers:
                assert answer.result(timeout=10)["actions"].shape == (H, A)
            text = refused.result(timeout=10)
        ws.close()
        assert isinstance(text, str)
        assert message in text
        # The bad row never reached the VLA, nor broke its neighbours' batch into rows.
        assert sum(vla.batch_sizes) == len(good)
        assert max(vla.batch_sizes) > 1, vla.batch_sizes
        for client in good:
            client._ws.close()


class _NaNOnPrompt(FakeVLA):
    """Returns NaN actions for the prompt "overflow", as a VLA does when fed 1e38."""

    def infer(self, observations, prompts, noise_seeds=None):
        out = super().infer(observations, prompts, noise_seeds)
        out[[p == "overflow" for p in prompts]] = np.nan
        return out


def test_non_finite_vla_output_is_an_error_for_that_row_never_a_reply():
    vla = _NaNOnPrompt(delay_s=0.01)
    with PolicyServer(vla, port=0, batch_wait_ms=50.0) as server:
        good = WebsocketClientPolicy("127.0.0.1", server.port)
        bad = WebsocketClientPolicy("127.0.0.1", server.port)
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            ok = pool.submit(good.infer, _request(prompt="fine"))
            boom = pool.submit(bad.infer, _request(prompt="overflow"))
            assert np.isfinite(ok.result(timeout=10)["actions"]).all()
            with pytest.raises(
                RuntimeError, match="VLAError: the served VLA returned NaN or infinite actions"
            ):
                boom.result(timeout=10)
        good._ws.close()


def test_a_frame_over_the_limit_is_closed_before_it_is_read():
    with PolicyServer(FakeVLA(), port=0, limits=WireLimits(max_frame_mb=1.0)) as server:
        with websockets.sync.client.connect(server.url, **protocol.SOCKET_OPTIONS) as ws:
            ws.recv(timeout=5)
            ws.send(msgpack_numpy.packb(_request() | {"big": np.zeros(2**20 + 1, np.uint8)}))
            with pytest.raises(websockets.ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1009  # "message too big", with the limit in the reason
        assert "exceeds limit" in closed.value.rcvd.reason
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        reply = client.infer(_request() | {"image": np.zeros(2**19, np.uint8)})  # under the limit: fine
        assert reply["actions"].shape == (H, A)
        client._ws.close()


def test_without_tracebacks_the_error_frame_is_one_line():
    with PolicyServer(FakeVLA(fail_on="explode"), port=0, limits=WireLimits(tracebacks=False)) as server:
        text = _raw(server, b"\xc1 not msgpack")
        assert text.startswith("RequestError: request is not msgpack-numpy")
        assert "\n" not in text
        text = _raw(server, msgpack_numpy.packb(_request(prompt="explode")))
        assert text == "ValueError: fake model crash on prompt 'explode'"
    with PolicyServer(FakeVLA(fail_on="explode"), port=0) as server:  # openpi's default: the traceback
        assert "Traceback (most recent call last)" in _raw(
            server, msgpack_numpy.packb(_request(prompt="explode"))
        )


def test_non_numeric_arrays_never_reach_the_vla():
    evil = {b"__ndarray__": True, b"data": b"A" * 8, b"dtype": "|O", b"shape": [1]}
    vla = FakeVLA()
    with PolicyServer(vla, port=0) as server:
        text = _raw(server, msgpack.packb(_request() | {"evil": evil}, default=msgpack_numpy.pack_array))
        assert "'|O' (kind 'O') is not allowed" in text
        assert vla.batch_sizes == []
        client = WebsocketClientPolicy("127.0.0.1", server.port)
        assert client.infer(_request())["actions"].shape == (H, A)
        client._ws.close()
