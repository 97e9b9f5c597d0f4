"""The steered VLA: NR/RFT/CP decide once per episode at o_0, refusals pass the instruction through,
every decision, ψ and ℓ_t is logged, the budget falls back, and async mode never blocks the VLA."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from steer_fakes import EchoPromptVLA
from steer_fakes import FakeLFP
from steer_fakes import PsiHead
from steer_fakes import obs

from vlasteer.deploy.steering import AsyncLFP
from vlasteer.deploy.steering import SteerConfig
from vlasteer.deploy.steering import SteeredVLA
from vlasteer.deploy.steering import Steerer
from vlasteer.deploy.steering import make_gate
from vlasteer.deploy.steering import steered_source
from vlasteer.errors import ConfigError
from vlasteer.rollouts.language_sources import LanguageSourceError
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA
from vlasteer.testing.fakes import point_specs
from vlasteer.thresholds import Threshold


def _steerer(variant: str, lfp: FakeLFP, tmp_path=None, q_hat: float = 0.5, **kw) -> Steerer:
    threshold = None
    if variant == "CP":
        threshold = tmp_path / "threshold.json"
        Threshold(q_hat=q_hat, method="conformal", alpha=0.1, m=20, k=19).save(threshold)
    cfg = SteerConfig(variant=variant, threshold=threshold, **kw)
    return Steerer(lfp, make_gate(cfg, lfp, PsiHead()), cfg)


def test_nr_always_steers_even_when_psi_is_negative():
    lfp = FakeLFP()
    steerer = _steerer("NR", lfp)
    out = steerer.rewrite(obs([1.0, 2.0], psi=[-5.0, -0.1]), ["open the drawer", "close it"])
    assert out == ["steer: open the drawer @1", "steer: close it @2"]
    assert [steerer.record(s).steer for s in (0, 1)] == [True, True]
    assert [steerer.record(s).psi for s in (0, 1)] == pytest.approx([-5.0, -0.1])


def test_rft_refuses_below_zero_and_passes_the_instruction_through_unchanged():
    lfp = FakeLFP()
    steerer = _steerer("RFT", lfp)
    tasks = ["put the  green_cube in the bowl", "stack the blocks"]
    for step in range(3):
        out = steerer.rewrite(obs([step, step], psi=[-0.2, 0.0]), tasks)
        assert out[0] == tasks[0]  # byte for byte, not cleaned or re-generated
        assert out[1] == f"steer: stack the blocks @{step}"
    assert lfp.generate_calls == [1, 1, 1]  # refused rows never reach the LFP
    assert steerer.record(0).steer is False
    assert steerer.record(1).steer is True


def test_cp_uses_the_calibrated_threshold(tmp_path):
    lfp = FakeLFP()
    steerer = _steerer("CP", lfp, tmp_path, q_hat=0.5)
    out = steerer.rewrite(obs([0.0, 0.0, 0.0], psi=[0.3, 0.5, 0.9]), ["a", "b", "c"])
    assert out == ["a", "steer: b @0", "steer: c @0"]


def test_cp_without_threshold_is_a_config_error():
    with pytest.raises(ConfigError, match="threshold"):
        SteerConfig(variant="CP")
    with pytest.raises(ConfigError, match="head"):
        make_gate(SteerConfig(variant="RFT"), FakeLFP(), None)


def test_decision_is_made_once_per_episode_at_o0():
    lfp = FakeLFP()
    steerer = _steerer("RFT", lfp)
    steerer.rewrite(obs([0.0], psi=[1.0]), ["task"])
    # ψ would now refuse, but the episode's decision holds
    assert steerer.rewrite(obs([1.0], psi=[-1.0]), ["task"]) == ["steer: task @1"]
    assert lfp.feature_calls == [1]
    # a new episode (explicit start) re-runs the gate on its own o_0
    assert steerer.rewrite(obs([2.0], psi=[-1.0]), ["task"], episode_start=[True]) == ["task"]
    # a prompt change also starts a new episode
    assert steerer.rewrite(obs([3.0], psi=[1.0]), ["other task"]) == ["steer: other task @3"]
    assert lfp.feature_calls == [1, 1, 1]
    episodes = list(steerer.source.records)
    assert [r.steer for r in episodes] == [True, False, True]
    assert [r.psi for r in episodes] == [1.0, -1.0, 1.0]


def test_every_prompt_is_logged_and_is_what_the_vla_saw():
    lfp = FakeLFP()
    vla = EchoPromptVLA()
    steered = SteeredVLA(
        vla, lfp, make_gate(SteerConfig(variant="RFT"), lfp, PsiHead()), SteerConfig(variant="RFT")
    )
    assert steered.metadata == vla.metadata
    for step in range(4):
        steered.infer(obs([step, step], psi=[1.0, -1.0]), ["go", "stay"])
        assert steered.last_prompts == [f"steer: go @{step}", "stay"]
    assert vla.prompts_seen == [p for step in range(4) for p in (f"steer: go @{step}", "stay")]
    assert steered.record(0).prompts == [f"steer: go @{s}" for s in range(4)]
    assert steered.record(1).prompts == ["stay"] * 4
    assert len(steered.record(0).step_ms) == 4


def test_rollout_path_records_the_decision_and_every_l_t():
    env = PointReachEnv(3)
    lfp = FakeLFP()

    def gate(observations, tasks):  # steer slot-independent: by the episode's task
        return ["left" in t for t in tasks]

    source = steered_source(SteerConfig(variant="NR"), lfp, gate)
    specs = point_specs(6)
    results = run_episodes(env, PromptedPointVLA(), source, specs, progress=False)
    for r in results:
        rec = source.record_for(r.spec)
        assert rec is not None
        assert rec.steer == r.gate == ("left" in r.instruction)
        assert rec.prompts == r.prompts
        if r.gate:
            assert all(p.startswith("steer: ") for p in r.prompts)
        else:
            assert set(r.prompts) == {r.instruction}


def test_rollout_path_puts_psi_into_the_episode_record():
    from vlasteer.calibration import ImprovementGate
    from vlasteer.thresholds import Threshold

    class Head:
        def predict(self, features):
            return features[:, 0]

    def features(observations, tasks):
        return np.array([[0.5 if "left" in t else -0.5] for t in tasks])

    gate = ImprovementGate(features, Head(), Threshold.fixed(0.0))
    source = steered_source(SteerConfig(variant="RFT"), FakeLFP(), gate)
    specs = point_specs(6)
    results = run_episodes(PointReachEnv(3), PromptedPointVLA(), source, specs, progress=False)
    for r in results:
        expected = 0.5 if "left" in r.instruction else -0.5
        assert r.psi == pytest.approx(expected) == source.record_for(r.spec).psi
        assert r.gate == (expected >= 0)


def test_budget_lfp_failure_forwards_the_instruction_and_logs_why():
    lfp = FakeLFP()
    steerer = _steerer("NR", lfp, budget_ms=500)
    lfp.fail = True
    assert steerer.rewrite(obs([0.0]), ["pick"]) == ["pick"]
    ((step, why),) = steerer.record(0).fallbacks
    assert step == 0
    assert "RuntimeError" in why
    assert "fake LFP crashed" in why
    lfp.fail = False
    assert steerer.rewrite(obs([1.0]), ["pick"]) == ["steer: pick @1"]  # the next step steers again


def test_budget_hanging_lfp_forwards_the_instruction_within_the_budget():
    lfp = FakeLFP()
    steerer = _steerer("NR", lfp, budget_ms=100)
    lfp.hang = threading.Event()
    try:
        for _ in range(3):  # the hung call keeps the worker: later calls fail fast, they never pile up
            t0 = time.perf_counter()
            assert steerer.rewrite(obs([0.0]), ["pick"]) == ["pick"]
            assert time.perf_counter() - t0 < 0.4
        assert len(lfp.generate_calls) == 1
        assert all("timeout" in why for _, why in steerer.record(0).fallbacks)
    finally:
        lfp.hang.set()


def test_gate_failure_refuses_the_episode():
    lfp = FakeLFP()
    lfp.fail_features = True
    steerer = _steerer("RFT", lfp, budget_ms=500)
    assert steerer.rewrite(obs([0.0], psi=[9.0]), ["pick"]) == ["pick"]
    rec = steerer.record(0)
    assert rec.steer is False
    assert "gate failed" in rec.fallbacks[0][1]


def test_without_fallback_faults_are_raised_for_the_rollout_engine():
    lfp = FakeLFP()
    lfp.fail = True
    steerer = _steerer("NR", lfp, fallback=False)
    with pytest.raises(LanguageSourceError, match="fake LFP crashed"):
        steerer.rewrite(obs([0.0]), ["pick"])


def test_async_never_blocks_the_vla_and_publishes_updates():
    lfp = FakeLFP(latency_s=0.3)
    cfg = SteerConfig(variant="NR", mode="async")
    steerer = Steerer(lfp, make_gate(cfg, lfp, None), cfg)
    try:
        t0 = time.perf_counter()
        first = steerer.rewrite(obs([0.0]), ["pick"])
        assert first == ["pick"]  # documented choice: the instruction until the first ℓ arrives
        outs = [first]
        for step in range(1, 5):
            outs.append(steerer.rewrite(obs([step]), ["pick"]))
        assert time.perf_counter() - t0 < 0.2  # five replan steps in far less than one LFP call
        time.sleep(0.8)  # the worker publishes
        later = steerer.rewrite(obs([9.0]), ["pick"])[0]
        assert later.startswith("steer: pick @")
        # it used the newest observation it had been handed, not the oldest queued one
        assert later in ("steer: pick @0", "steer: pick @4")
        inner = steerer.source.inner
        assert isinstance(inner, AsyncLFP)
        assert inner.staleness
        assert inner.generate_ms
        assert len(lfp.generate_calls) <= 3  # stale requests were coalesced
    finally:
        steerer.close()


def test_async_drops_outputs_of_an_episode_that_ended():
    lfp = FakeLFP(latency_s=0.2)
    cfg = SteerConfig(variant="NR", mode="async")
    steerer = Steerer(lfp, make_gate(cfg, lfp, None), cfg)
    try:
        steerer.rewrite(obs([1.0]), ["old task"])
        steerer.rewrite(obs([2.0]), ["new task"])  # a new episode before the old one's ℓ arrived
        time.sleep(0.7)
        out = steerer.rewrite(obs([3.0]), ["new task"])[0]
        assert "old task" not in out
    finally:
        steerer.close()


def test_async_first_wait_waits_once_within_the_budget():
    lfp = FakeLFP(latency_s=0.1)
    cfg = SteerConfig(variant="NR", mode="async", async_first="wait", budget_ms=2000)
    steerer = Steerer(lfp, make_gate(cfg, lfp, None), cfg)
    try:
        assert steerer.rewrite(obs([5.0]), ["pick"]) == ["steer: pick @5"]
        t0 = time.perf_counter()
        steerer.rewrite(obs([6.0]), ["pick"])
        assert time.perf_counter() - t0 < 0.05  # only the first step waits
    finally:
        steerer.close()


def test_async_tells_the_lfp_the_line_it_last_published_for_the_episode():
    lfp = FakeLFP(latency_s=0.05)
    cfg = SteerConfig(variant="NR", mode="async", async_first="wait", budget_ms=2000)
    steerer = Steerer(lfp, make_gate(cfg, lfp, None), cfg)
    try:
        assert steerer.rewrite(obs([5.0]), ["pick"]) == ["steer: pick @5"]
        steerer.rewrite(obs([6.0]), ["pick"])
        deadline = time.perf_counter() + 5.0
        while len(lfp.previous_seen) < 2 and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert lfp.previous_seen[:2] == [[""], ["steer: pick @5"]]
        steerer.rewrite(obs([7.0]), ["place"])  # a new episode: nothing said in it yet
        deadline = time.perf_counter() + 5.0
        while len(lfp.previous_seen) < 3 and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert lfp.previous_seen[2] == [""]
    finally:
        steerer.close()


def test_async_rollout_completes_with_a_slow_lfp():
    env = PointReachEnv(2)
    lfp = FakeLFP(latency_s=0.1)
    source = steered_source(
        SteerConfig(variant="NR", mode="async"), lfp, make_gate(SteerConfig(variant="NR"), lfp, None)
    )
    try:
        results = run_episodes(env, PromptedPointVLA(), source, point_specs(4), progress=False)
    finally:
        source.close()
    assert all(r.ok and r.gate for r in results)
    assert all(r.prompts[0] == r.instruction for r in results)
    assert max(max(r.lfp_ms) for r in results) < 50  # the hand-off, never the LFP's 100 ms
    assert math.isfinite(np.mean([len(r.prompts) for r in results]))
