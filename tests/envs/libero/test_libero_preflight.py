"""Preflight of a libero-ood run against real loopback servers: each failure names its field and fix."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from vlasteer.envs.libero.preflight import LiberoPreflightConfig
from vlasteer.envs.libero.preflight import preflight
from vlasteer.envs.libero.preflight import run_checks
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vla import VLAMetadata


class ConstantVLA:
    def __init__(self, action_dim: int, horizon: int = 10) -> None:
        self._meta = VLAMetadata(action_horizon=horizon, action_dim=action_dim, replan_steps=5)

    @property
    def metadata(self) -> VLAMetadata:
        return self._meta

    def infer(self, observations, prompts, noise_seeds=None):
        return np.zeros((len(prompts), self._meta.action_horizon, self._meta.action_dim), np.float32)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def checkpoint(tmp_path):
    folder = tmp_path / "qwen3-vl"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"model_type": "qwen3_vl"}))
    (folder / "model.safetensors").write_bytes(b"\0" * 8)
    return folder


def _config(**fields) -> LiberoPreflightConfig:
    return LiberoPreflightConfig(**{"check_simulator": False, "timeout_s": 5.0, **fields})


def test_a_ready_setup_passes(checkpoint):
    from vlasteer.vlas.openpi import PolicyServer

    with PolicyServer(ConstantVLA(7), port=0) as server:
        report = preflight(_config(vla_url=server.url, lfp_checkpoint=str(checkpoint)))
    assert report.failures == []
    assert report.vla == {"action_horizon": 10, "action_dim": 7, "replan_steps": 5}
    assert any("qwen3_vl" in line for line in report.passed)


def test_a_server_for_another_embodiment_is_refused():
    """Like openpi's servers, this one states no action shape: preflight probes it with one request."""
    from vlasteer.vlas.openpi import PolicyServer

    silent = {"action_horizon": None, "action_dim": None, "replan_steps": None}
    with PolicyServer(ConstantVLA(8, horizon=15), port=0, metadata=silent) as server:
        report = run_checks(_config(vla_url=server.url))
    (failure,) = report.failures
    assert failure.startswith("vla_url:")
    assert "8-d actions" in failure
    assert "7" in failure


def test_an_api_key_server_without_the_key_is_explained():
    from vlasteer.vlas.openpi import PolicyServer

    with PolicyServer(ConstantVLA(7), port=0, api_key="secret") as server:
        failures = run_checks(_config(vla_url=server.url)).failures
        assert run_checks(_config(vla_url=server.url, api_key="secret")).failures == []
    assert len(failures) == 1
    assert "api_key" in failures[0]


def test_every_failure_is_listed_with_its_field(tmp_path):
    port = _free_port()  # nothing listens there
    config = _config(
        vla_url=f"ws://127.0.0.1:{port}",
        lfp_checkpoint=str(tmp_path / "missing"),
        narrator_url=f"http://127.0.0.1:{port}/v1",
        timeout_s=1.0,
    )
    with pytest.raises(VlasteerError) as info:
        preflight(config)
    message = str(info.value)
    assert "3 problems" in message
    for field in ("vla_url:", "/healthz", "lfp_checkpoint:", "does not exist", "narrator_url:"):
        assert field in message


def test_checkpoint_folders_are_checked(tmp_path, checkpoint):
    (tmp_path / "empty").mkdir()
    report = run_checks(
        _config(vla_url="ws://127.0.0.1:1", lfp_checkpoint=str(tmp_path / "empty"), timeout_s=0.5)
    )
    assert any("no config.json" in f for f in report.failures)
    (checkpoint / "model.safetensors").unlink()
    report = run_checks(_config(vla_url="ws://127.0.0.1:1", lfp_checkpoint=str(checkpoint), timeout_s=0.5))
    assert any("no *.safetensors" in f for f in report.failures)


def test_bad_values_fail_at_construction():
    with pytest.raises(ConfigError, match="timeout_s"):
        LiberoPreflightConfig(timeout_s=0)
    report = run_checks(_config(vla_url="ftp://x"))
    assert report.failures[0].startswith("vla_url:")
