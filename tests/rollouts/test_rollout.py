"""The rollout engine: receding horizon, limits and wait steps, batching and refill, seeds, faults."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.rollouts.episode_results import format_summary
from vlasteer.rollouts.episode_results import summarize
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.rollout import noise_seed
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.rollouts.rollout_config import RolloutConfig
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA
from vlasteer.testing.fakes import point_specs
from vlasteer.vla import VLAMetadata


class SpyEnv(PointReachEnv):
    """Records the actions each slot received, per step."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.sent: list[np.ndarray] = []

    def step(self, actions):
        self.sent.append(np.array(actions))
        return super().step(actions)


@dataclasses.dataclass
class RampVLA:
    """Chunk action j of every row is (j / 100, sign) so tests can see which chunk entries ran."""

    action_horizon: int = 7
    replan_steps: int = 3
    scale: float = 1.0
    calls: list[int] = dataclasses.field(default_factory=list)

    @property
    def metadata(self) -> VLAMetadata:
        return VLAMetadata(self.action_horizon, 2, self.replan_steps)

    def infer(self, observations, prompts, noise_seeds=None):
        self.calls.append(len(prompts))
        out = np.zeros((len(prompts), self.action_horizon, 2), np.float32)
        out[:, :, 0] = np.arange(self.action_horizon) / 100 * self.scale
        out[:, :, 1] = self.scale
        return out


def run(env, vla, specs, **kw):
    kw.setdefault("progress", False)
    return run_episodes(env, vla, TaskInstruction(), specs, **kw)


def test_executes_first_h_actions_of_each_chunk_and_replans():
    env = SpyEnv(1, max_steps=10)
    vla = RampVLA(action_horizon=7, replan_steps=3)
    [res] = run(env, vla, [EpisodeSpec("reach_left", seed=1)], record_steps=True)
    assert res.length == 10
    # h=3 from the metadata: chunk entries 0, 1, 2 run, then a new chunk; 10 steps need 4 chunks
    np.testing.assert_allclose(res.steps["action"][:, 0], [0, 0.01, 0.02] * 3 + [0])
    assert len(res.prompts) == len(res.vla_ms) == len(res.env_ms) == len(res.lfp_ms) == 4
    assert vla.calls == [1, 1, 1, 1]
    assert res.replan_steps == 3
    assert res.steps["state"].shape == (10, 3)
    assert res.steps["agent_image"].shape == (10, 8, 8, 3)


def test_explicit_replan_steps_override_metadata_and_must_fit_the_horizon():
    env = SpyEnv(1, max_steps=10)
    [res] = run(
        env,
        RampVLA(action_horizon=7, replan_steps=3),
        [EpisodeSpec("reach_left")],
        replan_steps=5,
        record_steps=True,
    )
    np.testing.assert_allclose(res.steps["action"][:, 0], [0, 0.01, 0.02, 0.03, 0.04] * 2)
    assert len(res.prompts) == 2
    with pytest.raises(ConfigError, match="action_horizon"):
        run(env, RampVLA(action_horizon=7), [EpisodeSpec("reach_left")], replan_steps=8)
    with pytest.raises(ConfigError, match="replan_steps"):
        RolloutConfig(replan_steps=0)


def test_max_steps_come_from_env_info_unless_overridden():
    # RampVLA moves right-up slowly and never reaches the left goal: every episode hits the limit
    specs = [EpisodeSpec("reach_left", seed=s) for s in range(3)]
    res = run(PointReachEnv(2), RampVLA(scale=0.0), specs)
    assert [r.length for r in res] == [40, 40, 40]  # reach_left's max_steps in the fake env
    assert not any(r.success for r in res)
    res = run(PointReachEnv(2), RampVLA(scale=0.0), specs, max_steps=12)
    assert [r.length for r in res] == [12, 12, 12]


def test_wait_steps_use_the_wait_action_and_are_not_counted():
    env = SpyEnv(1, wait_steps=4, max_steps=6)
    env.wait_action = np.array([-0.5, 0.25], np.float32)
    [res] = run(env, RampVLA(), [EpisodeSpec("reach_left")])
    sent = np.stack(env.sent)[:, 0]
    assert len(sent) == 4 + 6
    assert res.length == 6
    np.testing.assert_allclose(sent[:4], [[-0.5, 0.25]] * 4)
    np.testing.assert_allclose(sent[4:7, 0], [0, 0.01, 0.02])
    env = SpyEnv(1, wait_steps=2, max_steps=3)
    run(env, RampVLA(), [EpisodeSpec("reach_left")], wait_action=np.array([0.0, -1.0]))
    np.testing.assert_allclose(np.stack(env.sent)[:2, 0], [[0, -1], [0, -1]])


def test_actions_are_clipped_into_the_env_bounds():
    env = SpyEnv(1, max_steps=3)  # the fake env raises on |a| > 1, like the tabletop
    [res] = run(env, RampVLA(scale=50.0), [EpisodeSpec("reach_left")], record_steps=True)
    assert res.ok
    assert np.abs(np.stack(env.sent)).max() == pytest.approx(1.0)


def test_results_do_not_depend_on_batch_size_or_slot():
    specs = point_specs(23)
    ref = run(PointReachEnv(1), PromptedPointVLA(), specs)
    for b in (4, 16, 32):
        got = run(PointReachEnv(b), PromptedPointVLA(), specs)
        assert [(r.success, r.length, r.prompts) for r in got] == [
            (r.success, r.length, r.prompts) for r in ref
        ]
    rates = {s.key: s.rate for s in summarize(ref)}
    assert 0 < rates[("reach_left",)] < 1  # the fake is stochastic: the check above is not vacuous


def test_rng_seed_changes_the_noise():
    specs = point_specs(30)
    a = run(PointReachEnv(8), PromptedPointVLA(), specs, rng_seed=1)
    b = run(PointReachEnv(8), PromptedPointVLA(), specs, rng_seed=2)
    assert [r.length for r in a] != [r.length for r in b]
    assert noise_seed(1, specs[0], 0) != noise_seed(1, specs[0], 1) != noise_seed(2, specs[0], 1)


def test_refill_keeps_the_batch_full_and_renders_only_replanning_slots():
    env = PointReachEnv(4)
    vla = PromptedPointVLA()
    specs = point_specs(20)
    res = run(env, vla, specs)
    assert [r.spec for r in res] == specs
    replans = sum(len(r.prompts) for r in res)
    assert env.observed_rows == replans == sum(vla.calls)
    # aligned refill: nearly every call serves the whole batch of 4 (only the tail drains)
    assert np.mean(vla.calls) > 3.0
    steps = sum(r.length for r in res)
    assert env.step_calls < steps / 4 * 1.25  # slots are not left idle waiting for the slowest episode


def test_fewer_specs_than_slots_and_no_specs():
    res = run(PointReachEnv(8), PromptedPointVLA(), point_specs(3))
    assert len(res) == 3
    assert all(r.ok for r in res)
    assert run(PointReachEnv(2), PromptedPointVLA(), []) == []


def test_frames_and_subtasks_are_recorded_per_replan_step():
    [res] = run(
        PointReachEnv(1), PromptedPointVLA(), [EpisodeSpec("up_then_left", seed=2)], record_frames=True
    )
    assert res.frames.dtype == np.uint8
    assert res.frames.shape == (len(res.prompts), 8, 8, 3)
    assert len(res.subtasks) == len(res.prompts)
    assert res.subtasks[0] == "move up"
    [res] = run(PointReachEnv(1), PromptedPointVLA(), [EpisodeSpec("reach_left")])
    assert res.frames is None


def test_on_result_sees_every_episode_once():
    seen = []
    run(PointReachEnv(3), PromptedPointVLA(), point_specs(10), on_result=seen.append)
    assert sorted(r.index for r in seen) == list(range(10))


# -- infrastructure faults -------------------------------------------------------------------------


def test_nan_actions_are_a_retried_fault_not_a_failure():
    specs = point_specs(6)
    ref = run(PointReachEnv(3), PromptedPointVLA(), specs)
    res = run(PointReachEnv(3), PromptedPointVLA(nan_calls=frozenset({0})), specs)
    retried = [r for r in res if r.attempts > 1]
    assert len(retried) == 1
    assert retried[0].ok
    assert "NaN" in retried[0].faults[0]
    # the retry is the same episode: seeds make it reproduce the clean run exactly
    assert [(r.success, r.length) for r in res] == [(r.success, r.length) for r in ref]


def test_faults_that_persist_are_recorded_with_their_cause_and_excluded_from_rates():
    vla = PromptedPointVLA(nan_calls=frozenset(range(1000)))  # row 0 of every call is NaN
    res = run(PointReachEnv(2), vla, point_specs(4), max_attempts=2)
    errored = [r for r in res if not r.ok]
    assert errored
    assert all(r.attempts == 2 and len(r.faults) == 2 for r in errored)
    assert all(not r.success and "NaN" in r.error for r in errored)
    ok = [r for r in res if r.ok]
    total = summarize(res, by=())[0]
    assert total.episodes == len(ok)
    assert total.errors == len(errored)
    assert "infrastructure errors" in format_summary(res)


def test_vla_server_errors_are_retried_for_every_episode_of_the_call():
    res = run(PointReachEnv(4), PromptedPointVLA(fail_calls=frozenset({0})), point_specs(4))
    assert all(r.ok and r.attempts == 2 and "VLAError" in r.faults[0] for r in res)


def test_simulator_crash_is_a_fault_and_the_rerun_matches_a_clean_run():
    specs = point_specs(6)
    ref = run(PointReachEnv(3), PromptedPointVLA(), specs)
    res = run(PointReachEnv(3, crash_seeds=[4]), PromptedPointVLA(), specs)
    assert [(r.success, r.length) for r in res] == [(r.success, r.length) for r in ref]
    assert res[4].attempts == 2
    assert "physics blow-up" in res[4].faults[0]
    res = run(
        PointReachEnv(3, crash_seeds=[4], crashes_per_seed=5), PromptedPointVLA(), specs, max_attempts=3
    )
    assert "env.step failed" in res[4].error
    assert res[4].attempts == 3


def test_bad_input_is_raised_not_recorded():
    from vlasteer.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="reach_left"):
        run(PointReachEnv(2), PromptedPointVLA(), [EpisodeSpec("reach_lft")])


def test_mismatched_action_dims_fail_early():
    @dataclasses.dataclass
    class WideVLA(RampVLA):
        @property
        def metadata(self):
            return VLAMetadata(7, 3, 3)

    with pytest.raises(ConfigError, match="3-d actions"):
        run(PointReachEnv(1), WideVLA(), [EpisodeSpec("reach_left")])


def test_reset_failures_are_retried_then_reported():
    class FlakyReset(PointReachEnv):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.failures = 0

        def reset(self, specs, env_ids=None):
            if any(s.seed == 1 for s in specs) and self.failures < 1:
                self.failures += 1
                raise RuntimeError("scene failed to load")
            super().reset(specs, env_ids)

    res = run(FlakyReset(2), PromptedPointVLA(), point_specs(4))
    assert all(r.ok for r in res)
    assert [r.attempts for r in res][:2] == [2, 2]  # both episodes of the failed reset call were retried
    assert "scene failed to load" in res[1].faults[0]


def test_engine_drives_the_real_tabletop_batch_independently():
    from vlasteer.envs import tabletop

    @dataclasses.dataclass
    class SeededNoiseVLA:
        """Random chunks that depend only on each row's noise seed (a stand-in for a trained VLA)."""

        @property
        def metadata(self):
            return VLAMetadata(10, 3, 5)

        def infer(self, observations, prompts, noise_seeds=None):
            assert observations["agent_image"].shape[1:] == (32, 32, 3)
            return np.stack([np.random.default_rng(int(s)).uniform(-1.5, 1.5, (10, 3)) for s in noise_seeds])

    names = list(tabletop.TASKS)[:3]
    specs = [EpisodeSpec(task=names[i % 3], seed=i) for i in range(5)]

    def go(b):
        env = tabletop.TabletopEnv(num_envs=b, config=tabletop.TabletopConfig(image_size=32))
        return run(env, SeededNoiseVLA(), specs, max_steps=23, record_frames=True)

    one, many = go(1), go(4)
    assert [(r.length, r.success, r.prompts, r.subtasks) for r in one] == [
        (r.length, r.success, r.prompts, r.subtasks) for r in many
    ]
    for r in many:
        assert r.ok
        assert r.length == 23  # random actions do not solve a task in 23 steps
        assert len(r.prompts) == 5  # ceil(23 / h=5) replans
        assert r.frames.shape == (5, 32, 32, 3)
        assert r.subtasks[0] in tabletop.TASKS[r.spec.task].subtasks
        np.testing.assert_array_equal(r.frames, one[r.index].frames)


def test_a_vla_that_stays_down_stops_the_run_with_a_clear_error():
    from vlasteer.rollouts.rollout import VLAUnavailableError

    seen = []
    vla = PromptedPointVLA(fail_calls=frozenset(range(3, 1000)))  # up for 3 calls, then down
    with pytest.raises(VLAUnavailableError, match="4 calls in a row"):
        run(
            PointReachEnv(2), vla, point_specs(50), on_result=seen.append, max_attempts=2,
            config=RolloutConfig(max_consecutive_vla_failures=4, progress=False),
        )  # fmt: skip
    assert len(vla.calls) == 3 + 4
    # episodes that finished or used up their attempts before the stop were delivered
    errored = [r for r in seen if not r.ok]
    assert errored
    assert all("VLAError" in r.error for r in errored)
