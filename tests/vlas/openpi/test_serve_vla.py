"""``vlasteer serve-vla``: config checks, loading a VLA by name, and the real command over the wire."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from openpi_fakes import A
from openpi_fakes import FakeVLA
from openpi_fakes import H
from openpi_fakes import free_port
from openpi_fakes import tabletop_obs

from vlasteer.deploy.serve_vla import ServeVLAConfig
from vlasteer.deploy.serve_vla import build_server
from vlasteer.deploy.serve_vla import load_vla
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLAError
from vlasteer.vlas.openpi import OpenPIClientConfig
from vlasteer.vlas.openpi import OpenPIVLA
from vlasteer.vlas.openpi import PolicyServer
from vlasteer.vlas.openpi import check_health

HERE = Path(__file__).parent
ROOT = HERE.parents[2]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"vla": "nonsense"}, "module:factory"),
        ({"port": 70000}, "port"),
        ({"max_batch": 0}, "max_batch"),
        ({"batch_wait_ms": -1.0}, "batch_wait_ms"),
        ({"text_cache_mb": -1.0}, "text_cache_mb"),
    ],
)
def test_bad_config_names_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message):
        ServeVLAConfig(**overrides)


def test_load_vla_by_factory_path_and_clear_errors():
    assert isinstance(load_vla("openpi_fakes:make_fake_vla"), FakeVLA)
    with pytest.raises(VlasteerError, match="cannot import"):
        load_vla("no_such_module_xyz:make")
    with pytest.raises(VlasteerError, match="has no 'nope'"):
        load_vla("openpi_fakes:nope")
    with pytest.raises(VlasteerError, match="not a VLA"):
        load_vla("openpi_fakes:free_port")


def test_build_server_uses_the_api_key_from_the_environment(monkeypatch):
    monkeypatch.setenv("VLASTEER_API_KEY", "from-env")
    server = build_server(ServeVLAConfig(vla="openpi_fakes:make_fake_vla", port=0))
    with server:
        assert server.metadata["needs_api_key"]
        config = OpenPIClientConfig(url=server.url, adapter="tabletop", api_key="from-env")
        with OpenPIVLA(config) as client:
            assert client.infer(tabletop_obs(2), ["a", "b"]).shape == (2, H, A)


def test_wire_flags_reach_the_server():
    from vlasteer.config import parse

    argv = ["--vla", "openpi_fakes:make_fake_vla", "--port", "0", "--wire.max-prompt-chars", "10"]
    cfg = parse(
        ServeVLAConfig, [*argv, "--wire.no-tracebacks", "--wire.max-frame-mb", "2"], prog="x", description=""
    )
    with build_server(cfg) as server:
        assert (server.limits.max_prompt_chars, server.limits.max_frame_bytes) == (10, 2 * 2**20)
        config = OpenPIClientConfig(url=server.url, adapter="tabletop", max_reconnects=0)
        with OpenPIVLA(config) as client, pytest.raises(VLAError) as info:
            client.infer(tabletop_obs(1), ["a prompt of 25 characters"])
        assert "prompt has 25 characters; the limit is 10 (--wire.max-prompt-chars)" in str(info.value)
        assert "Traceback" not in str(info.value)


def _as_from_a_shell() -> None:
    """The child starts with SIGINT deliverable, as from a terminal, whatever the test process's signal state."""
    signal.pthread_sigmask(signal.SIG_SETMASK, set())
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start_command(port: int) -> subprocess.Popen:
    """``vlasteer serve-vla`` serving the fake VLA, in a subprocess, once /healthz answers."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(HERE), str(ROOT / "src")]),
        "OMP_NUM_THREADS": "1",
    }
    command = [sys.executable, "-m", "vlasteer.cli", "serve-vla", "--vla", "openpi_fakes:make_fake_vla"]
    process = subprocess.Popen(
        [*command, "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=_as_from_a_shell,
    )
    deadline = time.monotonic() + 30
    while not check_health(f"ws://127.0.0.1:{port}", timeout_s=0.5):
        if process.poll() is not None:
            raise AssertionError(f"serve-vla exited early:\n{process.stdout.read()}")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError("serve-vla did not come up within 30 s")
        time.sleep(0.1)
    return process


@pytest.mark.slow
def test_the_command_serves_until_ctrl_c():
    port = free_port()
    process = _start_command(port)
    try:
        with OpenPIVLA(OpenPIClientConfig(url=f"ws://127.0.0.1:{port}", adapter="tabletop")) as client:
            actions = client.infer(tabletop_obs(3), ["a", "b", "c"])
        np.testing.assert_allclose(actions, FakeVLA().infer(tabletop_obs(3), ["a", "b", "c"]), rtol=1e-6)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=60)  # ~2 s idle; generous for a loaded CI box
        assert process.returncode == 0, output
        assert "serving openpi_fakes:make_fake_vla (H=10, A=3, h=5)" in output
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


@pytest.mark.slow
def test_a_server_process_killed_mid_episode_is_a_clear_error():
    port = free_port()
    process = _start_command(port)
    try:
        config = OpenPIClientConfig(url=f"127.0.0.1:{port}", adapter="tabletop", reconnect_backoff_s=0.1)
        with OpenPIVLA(config) as client:
            assert client.infer(tabletop_obs(4), ["a"] * 4).shape == (4, H, A)
            process.kill()  # SIGKILL: no close frame, no goodbye
            process.wait(timeout=10)
            started = time.monotonic()
            with pytest.raises(VLAError, match=r"cannot reach|closed the connection"):
                client.infer(tabletop_obs(4), ["a"] * 4)
            assert time.monotonic() - started < 5.0
    finally:
        if process.poll() is None:
            process.kill()
        process.communicate()


@pytest.mark.slow
def test_serves_the_builtin_vla_end_to_end():
    # The real pair: the tabletop's observations and the built-in VLA, over the wire and back.
    obs = _tabletop_observation(batch=2)
    vla = _builtin_vla(state_dim=obs["state"].shape[1])
    meta = vla.metadata
    seeds = np.array([3, 4])
    prompts = ["pick up the red cube", "put the cube in the basket"]
    # In-process first: it loads MiniLM (40 s on a loaded 2-core box), which must not count against
    # the client's 30 s request timeout.
    local = vla.infer(obs, prompts, seeds)
    with (
        PolicyServer(vla, port=0) as server,
        OpenPIVLA(OpenPIClientConfig(url=server.url, adapter="tabletop")) as client,
    ):
        assert client.metadata == meta
        remote = client.infer(obs, prompts, seeds)
        again = client.infer(obs, prompts, seeds)
    assert remote.shape == (2, meta.action_horizon, meta.action_dim)
    # Seeded sampling is reproducible over the wire. Not bit for bit: the server's micro-batching may
    # group the two requests differently, and the VLA's rows are batch-independent only to float rounding.
    np.testing.assert_allclose(remote, again, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(remote, local, rtol=1e-4, atol=1e-5)  # and equals in-process inference


def _builtin_vla(state_dim: int):
    """The shipped checkpoint, or, until it ships, a randomly initialised network of the same kind."""
    from vlasteer.vlas.builtin import DEFAULT_CHECKPOINT
    from vlasteer.vlas.builtin import load_builtin_vla

    if DEFAULT_CHECKPOINT.exists():
        return load_builtin_vla()
    import torch

    from vlasteer.vlas.builtin import BuiltinVLA
    from vlasteer.vlas.builtin.model import ModelConfig
    from vlasteer.vlas.builtin.model import VLANet

    torch.manual_seed(0)
    return BuiltinVLA(VLANet(ModelConfig(state_dim=state_dim)))


def _tabletop_observation(batch: int) -> dict[str, np.ndarray]:
    """A real tabletop observation in the VLA's training scene."""
    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop import TASKS
    from vlasteer.envs.tabletop import TabletopEnv

    env = TabletopEnv(num_envs=batch)
    task = next(iter(TASKS))
    env.reset([EpisodeSpec(task=task, seed=i) for i in range(batch)])
    return env.observe()
