"""The scripted expert: solves every task, follows subtask instructions, rejects what it cannot read."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TASKS
from vlasteer.envs.tabletop import ScriptedExpert
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.envs.tabletop.expert import hash_normal
from vlasteer.envs.tabletop.instructions import InstructionError
from vlasteer.envs.tabletop.instructions import parse


def test_expert_solves_every_task_in_every_condition_with_noise():
    conds = ["nominal", "viewpoint_distractors"]
    specs = [EpisodeSpec(task=t, condition=c, seed=s) for t in TASKS for c in conds for s in range(3)]
    env = TabletopEnv(len(specs))
    env.reset(specs)
    expert = ScriptedExpert(noise=0.3, seed=0)
    while not env.done.all():
        env.step(expert.act(env))
    success = env.success().reshape(len(TASKS), -1)
    for name, rate in zip(TASKS, success.mean(1), strict=True):
        assert rate >= 5 / 6, f"expert solves {name} only {rate:.2f} of the time"
    assert env.t.max() < 0.75 * min(t.max_steps for t in TASKS.values()), "max_steps leaves the expert slack"


@pytest.mark.parametrize("perturbation", ["nominal", "sood1", "sood4"])
def test_expert_follows_the_episode_instruction_including_paraphrases(perturbation):
    env = TabletopEnv(2)
    env.reset([EpisodeSpec(task=t, seed=5, perturbation=perturbation) for t in ("cube_sort", "bowl_drawer")])
    expert = ScriptedExpert(noise=0.2, seed=3)
    for _ in range(300):
        env.step(expert.act(env, [env.info(i).instruction for i in range(2)]))
    assert env.success().all()


def test_expert_follows_a_subtask_instruction_and_stops():
    env = TabletopEnv(2)
    env.reset([EpisodeSpec(task="cube_sort", seed=s) for s in (0, 1)])
    expert = ScriptedExpert(noise=0.2)
    red = env.layouts[0].names.index("red cube")
    for _ in range(80):
        env.step(expert.act(env, ["pick up the red cube"] * 2))
    assert (env.world.held == red).all(), "the expert picks the cube it is told to, wherever it is"
    assert not env.success().any()


def test_expert_noise_is_per_episode_not_per_batch():
    keys = np.array([1, 2, 3], np.uint64)
    a = hash_normal(keys, np.array([5, 5, 5], np.uint64), 2)
    b = hash_normal(keys[1:], np.array([5, 5], np.uint64), 2)
    np.testing.assert_array_equal(a[1:], b)
    assert abs(hash_normal(np.arange(4000, dtype=np.uint64), np.zeros(4000, np.uint64), 1).std() - 1) < 0.05


def test_parser_reads_generated_instructions_and_rejects_others():
    names = ["green cube", "red cube", "blue basket", "orange basket"]
    assert parse("put the green cube in the blue basket and the red cube in the orange basket", names) == [
        (2, 0, 2),
        (2, 1, 3),
    ]
    assert parse("pick up the red cube", names) == [(1, 1, 0)]
    with pytest.raises(InstructionError, match="no object called 'purple cube'"):
        parse("pick up the purple cube", names)
    with pytest.raises(InstructionError, match="cannot read"):
        parse("dance around the table", names)
    for task in TASKS.values():
        scene = [o.name for o in task.scene.objects]
        for text in (task.instruction, *task.subtasks, *task.paraphrases.values()):
            assert parse(text, scene)
