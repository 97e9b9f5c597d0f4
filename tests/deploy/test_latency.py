"""``vlasteer.deploy.latency``: the E6 measuring core the bench and ``vlasteer evaluate`` share.

A fake LFP with a known sleep and a VLA that echoes its prompt, on the built-in tabletop with short
episodes: the rows must put the LFP's latency on the critical path for sync and off it for async, pace
rounds to the robot clock, gate through the given ψ gate, and keep the bench's JSON fields.
"""

from __future__ import annotations

import math

import pytest
from steer_fakes import EchoPromptVLA
from steer_fakes import FakeLFP
from steer_fakes import PsiHead

from vlasteer.calibration import ImprovementGate
from vlasteer.deploy.latency import PacedVLA
from vlasteer.deploy.latency import markdown
from vlasteer.deploy.latency import measure
from vlasteer.deploy.latency import run_arm
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TRAIN_TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.thresholds import Threshold

ARMS = [("vla_only", None), ("sync", "fake"), ("async", "fake")]


def _specs(rep: int) -> list[EpisodeSpec]:
    return [EpisodeSpec(TRAIN_TASKS[i], "nominal", 100 * rep + i, "sood2") for i in range(2)]


@pytest.fixture(scope="module")
def env():
    return TabletopEnv(num_envs=2, config=TabletopConfig())


def test_sync_waits_for_the_lfp_and_async_does_not(env) -> None:
    lfp = FakeLFP(latency_s=0.03)
    rows = measure(
        env,
        EchoPromptVLA(dim=env.action_dim),
        ARMS,
        _specs,
        regimes=("free",),
        period_s=0.0,
        lfp={"fake": lfp},
        max_steps=30,
        progress=False,
    )
    by = {r["arm"]: r for r in rows}
    assert set(by) == {"vla_only", "sync", "async"}
    for r in rows:
        assert (r["regime"], r["episodes"], r["errors"], r["repeats"]) == ("free", 2, 0, 1)
        assert r["replan_rounds"] == 6  # 30 steps, 5 actions executed per replan, both episodes in one batch
        assert r["total_ms"] > 0
        assert r["replan_hz"] > 0
    assert by["vla_only"]["lfp_ms_critical_path"] < 5  # the task instruction costs nothing
    assert by["sync"]["lfp_ms_critical_path"] >= 25  # the 30 ms sleep, on every replan step
    assert by["sync"]["total_ms"] > by["vla_only"]["total_ms"] + 20
    assert by["async"]["lfp_ms_off_path"] >= 25  # the worker's generate time is measured off the path
    assert by["async"]["first_steps_on_instruction"] == 2  # the first step never waits
    # async never waits for ℓ_t: what it spends on the critical path is the hand-off, not the 30 ms sleep
    # (compared directly, not through wall-clock totals, which a loaded machine shuffles by tens of ms)
    assert by["async"]["lfp_ms_critical_path"] < 10
    assert by["vla_only"]["hz_vs_vla_only"] == 1.0
    assert "| sync | fake |" in markdown(rows, "free")


def test_paced_rounds_take_at_least_the_robot_period(env) -> None:
    rows = measure(
        env,
        EchoPromptVLA(dim=env.action_dim),
        ARMS[:2],
        _specs,
        regimes=("paced",),
        period_s=0.3,
        lfp={"fake": FakeLFP()},
        max_steps=15,
        progress=False,
    )
    for r in rows:
        # 3 rounds; the 2nd and 3rd VLA calls wait for the 300 ms clock (5 env steps take far less)
        assert r["replan_rounds"] == 3
        assert r["total_ms"] >= 300 * 2 / 3
        assert r["robot_clock_wait_ms"] > 0


def test_steered_arm_uses_the_given_gate(env) -> None:
    lfp = FakeLFP()
    gate = ImprovementGate(lfp.features, PsiHead(), Threshold.fixed(-math.inf))
    vla = PacedVLA(EchoPromptVLA(dim=env.action_dim))
    row = run_arm(env, vla, "sync", "fake", _specs(0), seed=0, lfp={"fake": lfp}, max_steps=10, gate=gate)
    assert lfp.feature_calls, "the ψ gate was not called at o_0"
    assert len(gate.last_scores) == 2
    assert row["episodes"] == 2


def test_arms_must_start_with_vla_only(env) -> None:
    with pytest.raises(ValueError, match="vla_only"):
        measure(env, EchoPromptVLA(), ARMS[1:], _specs, regimes=("free",), period_s=0.0, progress=False)
    with pytest.raises(ValueError, match="regime"):
        measure(env, EchoPromptVLA(), ARMS, _specs, regimes=("fast",), period_s=0.0, progress=False)
