"""Every language source the paper uses, driven through the real rollout engine on the fakes."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.lfp_io import PREVIOUS_LINE
from vlasteer.rollouts.language_sources import ClosedLoopLFP
from vlasteer.rollouts.language_sources import LanguageSource
from vlasteer.rollouts.language_sources import OpenLoopSequence
from vlasteer.rollouts.language_sources import OracleSubtasks
from vlasteer.rollouts.language_sources import StaticRewrite
from vlasteer.rollouts.language_sources import Steered
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.testing.fakes import EchoLanguagePolicy
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA
from vlasteer.testing.fakes import point_specs


def run(source, specs, b=3, **kw):
    return run_episodes(PointReachEnv(b), PromptedPointVLA(), source, specs, progress=False, **kw)


def test_every_source_implements_the_protocol():
    for src in (
        TaskInstruction(),
        OpenLoopSequence(["a"]),
        StaticRewrite("a"),
        ClosedLoopLFP(EchoLanguagePolicy()),
        Steered(TaskInstruction(), lambda o, t: [True] * len(t)),
        OracleSubtasks(),
    ):
        assert isinstance(src, LanguageSource)


def test_task_instruction_is_the_perturbed_instruction_at_every_step():
    res = run(
        TaskInstruction(),
        [EpisodeSpec("reach_left", seed=1, perturbation="sood1"), EpisodeSpec("reach_right")],
    )
    assert set(res[0].prompts) == {"head left"}
    assert res[0].instruction == "head left"
    assert set(res[1].prompts) == {"move to the right"}


def test_open_loop_sequence_is_indexed_by_replan_step_and_holds_the_last():
    seq = ["wander about", "move up", "move to the left"]
    [res] = run(OpenLoopSequence(seq), [EpisodeSpec("up_then_left", seed=3)], max_steps=40)
    assert len(res.prompts) == 8  # 40 steps / h=5
    assert res.prompts == [*seq, *["move to the left"] * 5]
    per_task = OpenLoopSequence(
        {"reach_left": ["move to the left"], "reach_right": ["x", "move to the right"]}
    )
    res = run(per_task, [EpisodeSpec("reach_left"), EpisodeSpec("reach_right")])
    assert set(res[0].prompts) == {"move to the left"}
    assert res[1].prompts[0] == "x"
    assert set(res[1].prompts[1:]) == {"move to the right"}


def test_open_loop_sequence_rejects_bad_sequences():
    with pytest.raises(ConfigError, match="one string"):
        OpenLoopSequence("move up")
    with pytest.raises(ConfigError, match="empty"):
        OpenLoopSequence([])
    with pytest.raises(ConfigError, match="no sequence for task 'reach_right'"):
        run(OpenLoopSequence({"reach_left": ["a"]}), [EpisodeSpec("reach_right")])


def test_open_loop_replay_of_the_oracle_sequence_reproduces_the_oracle_episode():
    # interactive search replays candidates open-loop: replaying what a closed-loop source said, with the
    # same seeds, must give the same episode
    specs = [EpisodeSpec("up_then_left", seed=s) for s in range(6)]
    closed = run(OracleSubtasks(), specs)
    assert any(r.success for r in closed)
    assert not all(r.success for r in closed)
    for spec, c in zip(specs, closed, strict=True):
        [replay] = run(OpenLoopSequence(c.prompts), [spec])
        assert replay.prompts == c.prompts
        assert (replay.success, replay.length) == (c.success, c.length)


def test_static_rewrite_holds_one_string_for_the_whole_episode():
    res = run(StaticRewrite("go left now"), point_specs(2))
    assert all(set(r.prompts) == {"go left now"} for r in res)
    res = run(
        StaticRewrite({"reach_left": "L", "reach_right": "R"}),
        point_specs(2, tasks=("reach_left", "reach_right")),
    )
    assert set(res[0].prompts) == {"L"}
    assert set(res[1].prompts) == {"R"}
    with pytest.raises(ConfigError, match="no rewrite"):
        run(StaticRewrite({"reach_left": "L"}), [EpisodeSpec("up_then_left")])


def test_closed_loop_lfp_is_queried_at_every_replan_step_with_the_instruction():
    lfp = EchoLanguagePolicy()
    res = run(ClosedLoopLFP(lfp), [EpisodeSpec("up_then_left", seed=0, perturbation="sood2")], b=1)
    [r] = res
    assert sum(lfp.calls) == len(r.prompts)
    assert r.prompts[0] == "up and then left (stage 0)"
    assert any("stage 1" in p for p in r.prompts)  # the LFP sees the current observation, not o_0
    assert all(ms >= 0 for ms in r.lfp_ms)


def test_closed_loop_lfp_tells_the_lfp_its_own_previous_line_and_forgets_it_between_episodes():
    class Recording(EchoLanguagePolicy):
        def __init__(self):
            super().__init__()
            self.seen: list[list[str]] = []

        def generate(self, observations, tasks):
            self.seen.append(list(observations[PREVIOUS_LINE]))
            return super().generate(observations, tasks)

    lfp = Recording()
    specs = [EpisodeSpec("up_then_left", seed=s) for s in range(2)]
    first, second = run(ClosedLoopLFP(lfp), specs, b=1)  # one slot: the second episode reuses it
    said = [*first.prompts, *second.prompts]
    seen = [row[0] for row in lfp.seen]
    assert seen == ["", *first.prompts[:-1], "", *second.prompts[:-1]]
    assert len(seen) == len(said)


def test_closed_loop_lfp_faults_are_infrastructure_errors():
    class Broken:
        def generate(self, observations, tasks):
            raise ConnectionError("LFP server down")

    class Short:
        def generate(self, observations, tasks):
            return ["only one"][: len(tasks) - 1]

    for policy, cause in ((Broken(), "LFP server down"), (Short(), "expected")):
        res = run(ClosedLoopLFP(policy), point_specs(2), max_attempts=2)
        assert all(not r.ok and cause in r.error and r.attempts == 2 for r in res)
    with pytest.raises(ConfigError, match="generate"):
        ClosedLoopLFP(object())


def test_steered_gate_decides_at_o0_and_the_decision_is_recorded():
    gate_calls = []

    def gate(obs0, tasks):
        gate_calls.append(len(tasks))
        assert obs0["agent_image"].shape[0] == len(tasks)
        return [t.endswith("left") for t in tasks]  # a fixed rule stands in for the calibrated head here

    lfp = EchoLanguagePolicy(prefix="steer: ")
    specs = [
        EpisodeSpec("reach_left", seed=1),
        EpisodeSpec("reach_right", seed=2),
        EpisodeSpec("up_then_left"),
    ]
    res = run(Steered(ClosedLoopLFP(lfp), gate), specs)
    assert sum(gate_calls) == 3  # once per episode, at o_0
    assert [r.gate for r in res] == [True, False, True]
    assert all(p.startswith("steer: ") for p in res[0].prompts)
    assert set(res[1].prompts) == {"move to the right"}  # refused: the instruction passes through
    assert sum(lfp.calls) == len(res[0].prompts) + len(res[2].prompts)  # the LFP is not run when refused
    assert all(r.gate is None for r in run(TaskInstruction(), specs))


def test_steered_gate_failure_is_a_fault():
    def gate(obs0, tasks):
        return [True]  # wrong length

    res = run(Steered(TaskInstruction(), gate), point_specs(2), b=2, max_attempts=1)
    assert all(not r.ok and "decisions" in r.error for r in res)


def test_oracle_subtasks_follow_simulator_state():
    [r] = run(OracleSubtasks(), [EpisodeSpec("up_then_left", seed=4)])
    assert r.prompts[0] == "move up"
    assert r.prompts[-1] == "move to the left"
    assert r.prompts == r.subtasks

    class NoOracle:
        def __init__(self):
            self.env = PointReachEnv(1)
            self.num_envs, self.action_dim = 1, 2

        def reset(self, specs, env_ids=None):
            self.env.reset(specs, env_ids)

        def step(self, a):
            return self.env.step(a)

        def observe(self, env_ids=None):
            return self.env.observe(env_ids)

        def info(self, i):
            return self.env.info(i)

    with pytest.raises(ConfigError, match="current_subtask"):
        run_episodes(
            NoOracle(), PromptedPointVLA(), OracleSubtasks(), [EpisodeSpec("reach_left")], progress=False
        )
    assert np.isfinite(r.vla_ms).all()


def test_one_source_per_spec_shares_the_batch_and_isolates_faults():
    class Broken:
        def generate(self, observations, tasks):
            raise ConnectionError("LFP down")

    specs = point_specs(6)
    sources = [OpenLoopSequence(["move up", "move to the left"])] * 3 + [ClosedLoopLFP(Broken())] * 3
    res = run_episodes(PointReachEnv(6), PromptedPointVLA(), sources, specs, progress=False, max_attempts=1)
    alone = run(OpenLoopSequence(["move up", "move to the left"]), specs[:3])
    assert [(r.success, r.length, r.prompts) for r in res[:3]] == [
        (r.success, r.length, r.prompts) for r in alone
    ]
    assert all(not r.ok and "LFP down" in r.error for r in res[3:])
    with pytest.raises(ConfigError, match="one per spec"):
        run_episodes(PointReachEnv(2), PromptedPointVLA(), [TaskInstruction()], specs, progress=False)


def test_steered_records_psi_from_an_improvement_gate_and_the_store_keeps_it(tmp_path):
    from vlasteer.calibration import ImprovementGate
    from vlasteer.rollouts.store import EpisodeStore
    from vlasteer.rollouts.store import run_stored
    from vlasteer.thresholds import Threshold

    class Head:  # ψ = +1 for "left" tasks, -1 otherwise, read from the features below
        def predict(self, features):
            return features[:, 0]

    def features(obs0, tasks):
        return np.array([[1.0 if t.endswith("left") else -1.0] for t in tasks])

    gate = ImprovementGate(features, Head(), Threshold.fixed(0.0))
    specs = [EpisodeSpec("reach_left", seed=1), EpisodeSpec("reach_right", seed=2)]
    source = Steered(ClosedLoopLFP(EchoLanguagePolicy(prefix="steer: ")), gate)
    res = run(source, specs)
    assert [(r.gate, r.psi) for r in res] == [(True, 1.0), (False, -1.0)]
    assert all(r.psi is None for r in run(TaskInstruction(), specs))

    store = EpisodeStore(tmp_path / "store")
    run_stored(store, "gated", PointReachEnv(num_envs=2), PromptedPointVLA(), source, specs, progress=False)
    store.flush()
    assert sorted((r.gate, r.psi) for r in store.results("gated")) == [(False, -1.0), (True, 1.0)]


def test_read_gate_pairs_each_decision_with_its_psi_when_the_gate_exposes_it():
    from vlasteer.rollouts.language_sources import GateResult
    from vlasteer.rollouts.language_sources import LanguageSourceError
    from vlasteer.rollouts.language_sources import read_gate

    def plain(o, t):
        return [1, 0]

    assert read_gate(plain, plain(None, None), 2) == GateResult([True, False], [None, None])

    class Scored:
        def __init__(self, scores):
            self.last_scores = scores

    assert read_gate(Scored([0.25, -1]), [True, False], 2) == GateResult([True, False], [0.25, -1.0])
    # ψ that does not match the batch is not attributed to anyone
    assert read_gate(Scored([0.25]), [True, False], 2).psi == [None, None]
    with pytest.raises(LanguageSourceError, match="gate returned 1 decisions for 2 episodes"):
        read_gate(plain, [True], 2)


def test_steered_hooks_let_a_subclass_change_how_the_gate_and_the_inner_source_are_called():
    from vlasteer.rollouts.language_sources import GateResult

    calls: list[tuple[str, list[int]]] = []

    class Logged(Steered):
        def decide(self, env_ids, obs):
            calls.append(("gate", list(env_ids)))
            return GateResult([i % 2 == 0 for i in env_ids], [float(i) for i in env_ids])

        def steered_prompts(self, env, env_ids, obs, replan_index):
            calls.append(("inner", list(env_ids)))
            return super().steered_prompts(env, env_ids, obs, replan_index)

    source = Logged(StaticRewrite("steered"), lambda o, t: [False] * len(t))
    res = run(source, point_specs(3), b=3, max_attempts=1)
    assert [r.gate for r in res] == [True, False, True]
    assert [r.psi for r in res] == [0.0, 1.0, 2.0]
    assert calls[0] == ("gate", [0, 1, 2])  # once, at o_0, for every episode that starts together
    inner = [ids for what, ids in calls[1:] if what == "inner"]
    assert inner
    assert all(ids and set(ids) <= {0, 2} for ids in inner)  # refused slot 1 never reaches the inner source
    assert [what for what, _ in calls].count("gate") == 1
    assert {p for r in res if r.gate for p in r.prompts} == {"steered"}
