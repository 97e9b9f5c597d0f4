"""Our openpi client: against our server, against openpi-shaped fake servers, and against every fault.

Each fault must end in a ``VLAError`` naming the cause, within a bounded time, never a hang.
"""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import websockets.sync.server
from openpi_fakes import A
from openpi_fakes import BoundedFakeVLA
from openpi_fakes import FakeVLA
from openpi_fakes import H
from openpi_fakes import free_port
from openpi_fakes import h
from openpi_fakes import raw_server
from openpi_fakes import tabletop_obs

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLA
from vlasteer.vla import VLAError
from vlasteer.vla import VLAMetadata
from vlasteer.vlas.openpi import OpenPIClientConfig
from vlasteer.vlas.openpi import OpenPIVLA
from vlasteer.vlas.openpi import PolicyServer
from vlasteer.vlas.openpi import protocol

FAST = {"connect_timeout_s": 2.0, "request_timeout_s": 2.0, "reconnect_backoff_s": 0.05, "max_reconnects": 2}


def _client(url: str, adapter: str = "tabletop", **overrides) -> OpenPIVLA:
    return OpenPIVLA(OpenPIClientConfig(url=url, adapter=adapter, **{**FAST, **overrides}))


def _replying(reply):
    """A raw-server request handler that answers every request with ``reply`` (bytes, str or a dict to pack)."""

    def on_request(connection, message):
        connection.send(reply if isinstance(reply, (bytes, str)) else protocol.packb(reply))

    return on_request


def test_client_drives_our_server_as_a_batched_vla():
    vla = FakeVLA()
    with PolicyServer(vla, port=0) as server, _client(server.url, num_connections=3) as client:
        assert isinstance(client, VLA)
        assert client.metadata == VLAMetadata(action_horizon=H, action_dim=A, replan_steps=h)
        obs = tabletop_obs(7)
        prompts = [f"pick up cube {i}" for i in range(7)]
        actions = client.infer(obs, prompts)
        assert actions.shape == (7, H, A)
        assert actions.dtype == np.float32
        np.testing.assert_allclose(actions, vla.infer(obs, prompts), rtol=1e-6)  # row i answers request i
        single = client.infer(tabletop_obs(1), ["x"])
        assert single.shape == (1, H, A)
        assert len(client.last_timings) == 1
        assert {"client_ms", "server_timing", "policy_timing"} <= set(client.last_timings[0])


def test_noise_seeds_over_the_wire_reproduce_the_same_chunks():
    vla = FakeVLA()
    # No send_noise_seeds: our server's metadata says it takes seeds, so the client sends them.
    with PolicyServer(vla, port=0) as server, _client(server.url) as client:
        obs, prompts = tabletop_obs(4), ["go"] * 4
        first = client.infer(obs, prompts, np.array([1, 2, 3, 4]))
        again = client.infer(obs, prompts, np.array([1, 2, 3, 4]))
        other = client.infer(obs, prompts, np.array([5, 6, 7, 8]))
        np.testing.assert_array_equal(first, again)
        assert not np.allclose(first, other)
        np.testing.assert_allclose(first, vla.infer(obs, prompts, np.array([1, 2, 3, 4])), rtol=1e-6)


def test_api_key_accepted_and_wrong_key_is_a_clear_error():
    with PolicyServer(FakeVLA(), port=0, api_key="secret") as server:
        with _client(server.url, api_key="secret") as client:
            assert client.infer(tabletop_obs(2), ["a", "b"]).shape == (2, H, A)
        with _client(server.url, api_key="nope") as client, pytest.raises(VLAError, match="401"):
            client.infer(tabletop_obs(1), ["a"])


def test_server_down_is_a_clear_error_quickly():
    # Defaults, and a batch far larger than the pool: one reconnect cycle, not one per request.
    started = time.monotonic()
    client = OpenPIVLA(
        OpenPIClientConfig(url=f"127.0.0.1:{free_port()}", adapter="tabletop", num_connections=2)
    )
    with client, pytest.raises(VLAError, match=r"cannot reach .* after 4 attempt"):
        client.infer(tabletop_obs(16), ["a"] * 16)
    assert time.monotonic() - started < 5.0


def test_server_dying_mid_episode_is_a_clear_error():
    server = PolicyServer(FakeVLA(), port=0).start()
    try:
        # Default backoff, and a batch 8x the pool: one failed reconnect cycle ends the whole batch.
        with OpenPIVLA(OpenPIClientConfig(url=server.url, adapter="tabletop", num_connections=2)) as client:
            assert client.infer(tabletop_obs(16), ["a"] * 16).shape == (16, H, A)
            server.stop()
            started = time.monotonic()
            with pytest.raises(VLAError, match=r"cannot reach|closed the connection"):
                client.infer(tabletop_obs(16), ["a"] * 16)
            assert time.monotonic() - started < 5.0
    finally:
        server.stop()


def test_server_dropping_the_connection_during_a_request_is_retried_then_an_error():
    calls = []

    def drop(connection, message):
        calls.append(1)
        connection.socket.close()  # the process died: no close frame, no reply

    with (
        raw_server(drop) as url,
        _client(url) as client,
        pytest.raises(VLAError, match="closed the connection during a request"),
    ):
        client.infer(tabletop_obs(1), ["a"])
    assert len(calls) == 1 + FAST["max_reconnects"], "bounded reconnects, each resending the request"


def test_server_recovering_after_a_drop_answers_the_retried_request():
    calls = []

    def flaky(connection, message):
        calls.append(1)
        if len(calls) == 1:
            connection.socket.close()
        else:
            connection.send(protocol.packb({"actions": np.zeros((H, A), np.float32)}))

    with raw_server(flaky) as url, _client(url) as client:
        assert client.infer(tabletop_obs(1), ["a"]).shape == (1, H, A)


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        (b"\xc1\xc1 garbage", "not msgpack"),
        # a hostile server's object array of pointers: refused by the codec, never built
        (
            msgpack.packb(
                {"actions": {b"__ndarray__": True, b"data": b"A" * 8, b"dtype": "|O", b"shape": [1]}}
            ),
            "not msgpack-numpy.*kind 'O'",
        ),
        ([1, 2], "expected a dict"),
        ({"action": np.zeros((H, A))}, "without 'actions'"),
        ({"actions": np.zeros(H)}, r"shape \(10,\)"),
        ({"actions": np.full((H, A), np.nan)}, "non-finite"),
        ({"actions": np.zeros((H, A + 1))}, r"shape \(10, 4\).*\(10, 3\)"),
        ({"actions": "forward"}, "not a numeric array"),
        ("Traceback (most recent call last):\n  boom", "raised an error:\nTraceback"),
    ],
)
def test_malformed_replies_are_clear_errors(reply, message):
    with raw_server(_replying(reply)) as url, _client(url) as client, pytest.raises(VLAError, match=message):
        client.infer(tabletop_obs(2), ["a", "b"])


def test_malformed_metadata_is_a_clear_error():
    with (
        raw_server(_replying(b""), metadata=b"\xc1 not msgpack") as url,
        _client(url) as client,
        pytest.raises(VLAError, match="metadata that is not msgpack"),
    ):
        client.infer(tabletop_obs(1), ["a"])


def test_slow_reply_times_out_without_hanging():
    release = threading.Event()

    def slow(connection, message):
        release.wait(timeout=10)

    try:
        with raw_server(slow) as url, _client(url, request_timeout_s=0.5) as client:
            started = time.monotonic()
            with pytest.raises(VLAError, match=r"no reply within 0\.5 s"):
                client.infer(tabletop_obs(3), ["a", "b", "c"])
            assert time.monotonic() - started < 3.0
            release.set()
    finally:
        release.set()


def test_silent_server_times_out_on_metadata():
    release = threading.Event()

    def handler(connection):
        release.wait(timeout=10)

    server = websockets.sync.server.serve(handler, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"ws://127.0.0.1:{server.socket.getsockname()[1]}"
        with _client(url, connect_timeout_s=0.5) as client:
            started = time.monotonic()
            with pytest.raises(VLAError, match="sent no metadata"):
                _ = client.metadata
            assert time.monotonic() - started < 3.0
    finally:
        release.set()
        server.shutdown()


def test_action_shape_is_read_from_the_reply_when_metadata_lacks_it():
    # openpi's pi0.5-DROID server: metadata without an action shape, (15, 8) chunks.
    droid_reply = _replying({"actions": np.zeros((15, 8), np.float32)})
    with raw_server(droid_reply, metadata={}) as url, _client(url, adapter="droid") as client:
        assert client.metadata == VLAMetadata(action_horizon=15, action_dim=8, replan_steps=8)
        obs = client.adapter.make_example(3)
        assert client.infer(obs, ["a", "b", "c"]).shape == (3, 15, 8)
    # pi0.5-LIBERO: (10, 7), replan every 5 by the LIBERO adapter's default.
    libero_reply = _replying({"actions": np.zeros((10, 7), np.float32)})
    with raw_server(libero_reply, metadata={}) as url, _client(url, adapter="libero") as client:
        assert client.metadata == VLAMetadata(action_horizon=10, action_dim=7, replan_steps=5)


def test_seeds_are_not_sent_to_servers_that_do_not_take_them():
    seen = []

    def record(connection, message):
        seen.append(protocol.unpackb(message))
        connection.send(protocol.packb({"actions": np.zeros((H, A), np.float32)}))

    with raw_server(record) as url, _client(url) as client:  # openpi-like metadata: no seed capability
        client.infer(tabletop_obs(2), ["a", "b"], np.array([1, 2]))
    assert seen
    assert all(protocol.SEED_KEY not in request for request in seen)
    with raw_server(record) as url, _client(url, send_noise_seeds=True) as client:  # forced on
        client.infer(tabletop_obs(2), ["a", "b"], np.array([1, 2]))
    assert sorted(request[protocol.SEED_KEY] for request in seen[-2:]) == [1, 2]


def test_requests_carry_the_adapters_keys():
    seen = []

    def record(connection, message):
        seen.append(protocol.unpackb(message))
        connection.send(protocol.packb({"actions": np.zeros((10, 7), np.float32)}))

    with raw_server(record, metadata={}) as url, _client(url, adapter="libero") as client:
        obs = client.adapter.make_example(2)
        client.infer(obs, ["put_the bowl\non the plate", "b"])
    request = seen[-1]  # seen[0] is the shape probe
    assert set(request) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
    assert request["observation/image"].shape == (224, 224, 3)
    assert sorted(r["prompt"] for r in seen[-2:]) == ["b", "put the bowl on the plate"]


def test_replan_steps_longer_than_the_chunk_is_a_config_error():
    with (
        PolicyServer(FakeVLA(), port=0) as server,
        _client(server.url, replan_steps=H + 1) as client,
        pytest.raises(ConfigError, match="replan_steps"),
    ):
        _ = client.metadata


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"url": "ftp://x"}, "scheme"),
        ({"request_timeout_s": 0}, "request_timeout_s"),
        ({"num_connections": 0}, "num_connections"),
        ({"adapter": "liberoo"}, "Did you mean 'libero'"),
    ],
)
def test_bad_config_names_the_field(overrides, message):
    with pytest.raises(VlasteerError, match=message):
        OpenPIClientConfig(**overrides)


def test_closed_client_refuses_to_infer():
    with PolicyServer(FakeVLA(), port=0) as server:
        client = _client(server.url)
        client.infer(tabletop_obs(1), ["a"])
        client.close()
        with pytest.raises(VLAError, match="closed"):
            client.infer(tabletop_obs(1), ["a"])


def test_a_pickled_client_arrives_unconnected_with_the_same_config():
    import pickle

    with PolicyServer(FakeVLA(), port=0) as server:
        client = _client(server.url, num_connections=2)
        client.infer(tabletop_obs(2), ["a", "b"])  # connected, with a thread pool
        clone = pickle.loads(pickle.dumps(client))  # what a Ray or process-pool worker receives
        assert clone.config == client.config
        assert clone.adapter == client.adapter
        assert clone.infer(tabletop_obs(2), ["a", "b"]).shape == (2, H, A)
        client.close()
        clone.close()


def test_adapter_input_errors_stay_input_errors():
    with PolicyServer(FakeVLA(), port=0) as server, _client(server.url, adapter="libero") as client:
        client._metadata = VLAMetadata(action_horizon=H, action_dim=A, replan_steps=h)  # skip the probe
        for batch in (1, 3):
            with pytest.raises(VlasteerError, match="state") as info:
                client.infer(
                    {"agent_image": np.zeros((batch, 8, 8, 3), np.uint8)}
                    | {"wrist_image": np.zeros((batch, 8, 8, 3), np.uint8)},
                    ["a"] * batch,
                )
            assert not isinstance(info.value, VLAError)


def test_a_tabletop_episode_runs_over_the_wire():
    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs import tabletop

    env = tabletop.TabletopEnv(num_envs=3)
    task = next(iter(tabletop.TASKS))
    env.reset([EpisodeSpec(task=task, seed=i) for i in range(3)])
    instructions = [env.info(i).instruction for i in range(3)]
    with PolicyServer(BoundedFakeVLA(dim=env.action_dim), port=0) as server, _client(server.url) as client:
        meta = client.metadata
        for _ in range(4):  # four replan steps of a receding-horizon loop
            chunk = client.infer(env.observe(), instructions)
            assert chunk.shape == (3, meta.action_horizon, env.action_dim)
            for t in range(meta.replan_steps):
                env.step(chunk[:, t])


def test_require_checks_health_and_the_action_dimension_up_front():
    with PolicyServer(FakeVLA(), port=0) as server, _client(server.url) as client:
        assert client.require(action_dim=A) == VLAMetadata(action_horizon=H, action_dim=A, replan_steps=h)
        with pytest.raises(VLAError, match=f"A={A}, but the environment takes 7"):
            client.require(action_dim=7)
    with _client(f"127.0.0.1:{free_port()}") as client, pytest.raises(VLAError, match="healthz"):
        client.require()


def test_a_failed_shape_probe_says_so():
    with (
        raw_server(_replying("Traceback: KeyError 'observation/image'"), metadata={}) as url,
        _client(url, adapter="droid") as client,
        pytest.raises(VLAError, match="probe request built from the droid adapter"),
    ):
        _ = client.metadata
