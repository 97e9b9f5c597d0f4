"""Test doubles for the openpi backend: a fake VLA and a raw websocket server with a scripted handler.

Not a conftest (several test folders have one and they would shadow each other without packages);
tests import what they need from here.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from collections.abc import Iterator
from collections.abc import Sequence

import numpy as np
import websockets.sync.server

from vlasteer.vla import VLAMetadata
from vlasteer.vlas.openpi import protocol

H, A, h = 10, 3, 5


class FakeVLA:
    """A batched VLA whose chunk row i is a function of (state[i], prompt[i], seed[i]) only.

    ``actions[i, t, a] = state[i, 0] + t + 10 * a + 0.001 * len(prompt)`` (+ seeded noise when
    seeds are given), so a test can tell which request got which row. ``fail_on`` makes infer raise
    for that prompt (a model crash); ``delay_s`` makes it slow.
    """

    def __init__(
        self, *, fail_on: str | None = None, delay_s: float = 0.0, horizon: int = H, dim: int = A
    ) -> None:
        self._metadata = VLAMetadata(action_horizon=horizon, action_dim=dim, replan_steps=min(h, horizon))
        self.fail_on = fail_on
        self.delay_s = delay_s
        self.batch_sizes: list[int] = []
        self._lock = threading.Lock()

    @property
    def metadata(self) -> VLAMetadata:
        return self._metadata

    def infer(self, observations, prompts: Sequence[str], noise_seeds=None) -> np.ndarray:
        with self._lock:
            self.batch_sizes.append(len(prompts))
        if self.fail_on is not None and self.fail_on in prompts:
            raise ValueError(f"fake model crash on prompt {self.fail_on!r}")
        if self.delay_s:
            time.sleep(self.delay_s)
        meta = self._metadata
        state = np.asarray(observations["state"], dtype=np.float32)
        t = np.arange(meta.action_horizon, dtype=np.float32)[None, :, None]
        a = np.arange(meta.action_dim, dtype=np.float32)[None, None, :]
        lengths = np.array([len(p) for p in prompts], dtype=np.float32)[:, None, None]
        actions = state[:, :1, None] + t + 10 * a + 0.001 * lengths
        if noise_seeds is not None:
            noise = np.stack(
                [np.random.default_rng(int(s)).normal(size=actions.shape[1:]) for s in noise_seeds]
            ).astype(np.float32)
            actions = actions + noise
        return actions.astype(np.float32)


def make_fake_vla() -> FakeVLA:
    """Factory for ``vlasteer serve-vla --vla openpi_fakes:make_fake_vla``."""
    return FakeVLA()


def tabletop_obs(batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "agent_image": rng.integers(0, 256, (batch, 16, 16, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (batch, 16, 16, 3), dtype=np.uint8),
        "state": np.arange(batch, dtype=np.float32)[:, None] * np.ones((1, 4), dtype=np.float32),
    }


@contextlib.contextmanager
def raw_server(
    on_request: Callable[[websockets.sync.server.ServerConnection, bytes | str], None],
    metadata: dict | bytes | None = None,
) -> Iterator[str]:
    """A scripted openpi-like server on a free loopback port; yields its ws URL.

    It sends ``metadata`` (a dict is msgpack-packed, bytes are sent raw) and then calls
    ``on_request(connection, message)`` for each message; the callback sends whatever it likes.
    """
    meta = {"action_horizon": H, "action_dim": A, "replan_steps": h} if metadata is None else metadata

    def handler(connection: websockets.sync.server.ServerConnection) -> None:
        try:
            connection.send(meta if isinstance(meta, bytes) else protocol.packb(meta))
            while True:
                on_request(connection, connection.recv())
        except websockets.ConnectionClosed:
            pass

    server = websockets.sync.server.serve(handler, "127.0.0.1", 0, **protocol.SOCKET_OPTIONS)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"ws://127.0.0.1:{server.socket.getsockname()[1]}"
    finally:
        server.shutdown()
        thread.join(timeout=5)


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class BoundedFakeVLA(FakeVLA):
    """``FakeVLA`` squashed into [-1, 1], so that its chunks are valid tabletop actions."""

    def infer(self, observations, prompts: Sequence[str], noise_seeds=None) -> np.ndarray:
        return np.tanh(0.1 * super().infer(observations, prompts, noise_seeds)).astype(np.float32)
