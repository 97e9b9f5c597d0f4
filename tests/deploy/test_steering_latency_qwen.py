"""E6 on the tiny Qwen3-VL (``bench/steering_latency.py --qwen-tiny``): the arms run the real Qwen3-VL LFP.

The tiny-Qwen loader the bench uses writes a tiny random checkpoint and loads it through ``Qwen3VLLFP``; one short
episode per arm on the built-in tabletop, with a VLA double that records the prompts it was given.
"""

from __future__ import annotations

import math

import pytest
import torch
from steer_fakes import EchoPromptVLA

from vlasteer.deploy.latency import LatencyBenchConfig
from vlasteer.deploy.latency import OracleView
from vlasteer.deploy.latency import PacedVLA
from vlasteer.deploy.latency import real_lfp
from vlasteer.deploy.latency import run_arm
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TRAIN_TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.errors import ConfigError
from vlasteer.testing.tiny_qwen import load_tiny_qwen_lfp

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def qwen_lfp(tmp_path_factory):
    return load_tiny_qwen_lfp(tmp_path_factory.mktemp("qwen") / "tiny-qwen3vl")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_qwen_tiny_arm_steers_the_vla_with_qwen_language(qwen_lfp, mode):
    env = OracleView(TabletopEnv(num_envs=1, config=TabletopConfig()))
    echo = EchoPromptVLA(horizon=10, dim=env.action_dim, replan=5)
    # a 0.5 s robot clock (4 s episode): the async worker's first generate (~0.1-0.3 s on an idle machine,
    # over 1 s on a loaded one) lands within the episode
    vla = PacedVLA(echo, period_s=0.5)
    spec = EpisodeSpec(task=TRAIN_TASKS[0], condition="nominal", perturbation="sood2", seed=7)
    row = run_arm(env, vla, mode, "qwen_tiny", [spec], seed=0, lfp={"qwen_tiny": qwen_lfp}, max_steps=40)
    assert (row["episodes"], row["errors"]) == (1, 0)
    assert row["replan_rounds"] == 8  # 40 steps, 5 actions executed per replan
    assert math.isfinite(row["total_ms"])
    assert row["replan_hz"] > 0
    instruction = env.info(0).instruction
    if mode == "sync":
        # every replan waited for the Qwen3-VL generate call, and the VLA got its line, not the instruction
        assert row["lfp_ms_critical_path"] > 0
        assert all(p != instruction for p in echo.prompts_seen)
    else:
        # the first step never waits (the documented default), the worker's generate time is measured
        assert echo.prompts_seen[0] == instruction
        assert row["first_steps_on_instruction"] == 1
        assert row["lfp_ms_off_path"] > 0
        assert any(p != instruction for p in echo.prompts_seen[1:])  # Qwen3-VL's ℓ reached the VLA


def test_real_lfp_arm_without_that_lfp_names_the_problem():
    with pytest.raises(KeyError, match="qwen_tiny"):
        real_lfp({"lfp": object()}, "qwen_tiny")


def test_qwen_dir_without_qwen_tiny_is_rejected():
    with pytest.raises(ConfigError, match="qwen-tiny"):
        LatencyBenchConfig(qwen_dir="/tmp/x")
