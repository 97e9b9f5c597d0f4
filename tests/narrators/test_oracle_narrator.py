"""The oracle narrator: ground-truth labels per frame and one decomposition per task, on real tabletop episodes."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import UnknownNameError
from vlasteer.narrator import NarrationError
from vlasteer.narrator import Narrator
from vlasteer.narrator import NarratorEpisode
from vlasteer.narrator import episode_from_rollout
from vlasteer.narrator import most_frequent
from vlasteer.narrators import make_narrator
from vlasteer.narrators.oracle import OracleNarrator
from vlasteer.phases.schema import NarrateConfig

REPLAN = 5


def expert_episodes(task: str, seeds: list[int]) -> list[NarratorEpisode]:
    """Roll the scripted expert out, recording the frame and env.current_subtask() every replan step."""
    from vlasteer.envs import tabletop

    env = tabletop.TabletopEnv(num_envs=len(seeds), config=tabletop.TabletopConfig(image_size=32))
    env.reset([EpisodeSpec(task=task, seed=s) for s in seeds])
    expert = tabletop.ScriptedExpert(noise=0.1, seed=0)
    frames: list[list[np.ndarray]] = [[] for _ in seeds]
    labels: list[list[str]] = [[] for _ in seeds]
    done = np.zeros(len(seeds), bool)
    for t in range(env.info(0).max_steps):
        if t % REPLAN == 0:
            obs = env.observe()
            current = env.current_subtask()
            for i in np.flatnonzero(~done):
                frames[i].append(obs["agent_image"][i])
                labels[i].append(current[i])
        done |= env.step(expert.act(env)).done
        if done.all():
            break
    return [
        NarratorEpisode(f"{task}/{s}", task, env.info(i).instruction, np.stack(frames[i]), tuple(labels[i]))
        for i, s in enumerate(seeds)
    ]


def test_oracle_labels_every_frame_with_the_tasks_decomposition():
    from vlasteer.envs import tabletop

    episodes = expert_episodes("cube_sort", [0, 1]) + expert_episodes("bowl_drawer", [2])
    result = OracleNarrator().narrate(episodes)
    assert isinstance(OracleNarrator(), Narrator)
    assert not result.failures
    for task in ("cube_sort", "bowl_drawer"):
        assert result.decompositions[task] == tuple(tabletop.TASKS[task].subtasks)
    for episode, narration in zip(episodes, result.narrations, strict=True):
        assert narration.episode_id == episode.episode_id
        assert len(narration.labels) == episode.num_frames
        assert narration.decomposition == result.decompositions[episode.task]  # consistent across videos
        assert narration.labels == episode.oracle_labels
        # The expert works through the subtasks: the narration starts at the first and reaches the last.
        indices = narration.label_indices()
        assert indices[0] == 0
        assert indices.max() == len(narration.decomposition) - 1
    rows = result.rows()
    assert len(rows) == sum(e.num_frames for e in episodes)
    assert rows[0]["language"] == tabletop.TASKS["cube_sort"].subtasks[0]


def test_oracle_reports_bad_episodes_and_keeps_the_rest():
    frames = np.zeros((3, 4, 4, 3), np.uint8)
    decomposition = {"t": ("a", "b")}
    good = NarratorEpisode("good", "t", "do t", frames, ("a", "a", "b"))
    unlabelled = NarratorEpisode("unlabelled", "t", "do t", frames)
    unknown = NarratorEpisode("unknown-task", "other", "do other", frames, ("a", "b", "b"))
    stray = NarratorEpisode("stray", "t", "do t", frames, ("a", "c", "b"))
    result = OracleNarrator(decomposition).narrate([good, unlabelled, unknown, stray])
    assert [n.episode_id for n in result.narrations] == ["good"]
    errors = {f.episode_id: f.error for f in result.failures}
    assert "record_subtasks=True" in errors["unlabelled"]
    assert "no decomposition for task 'other'" in errors["unknown-task"]
    assert "['c']" in errors["stray"]
    assert "'stray'" in errors["stray"]
    assert result.skipped == ["stray", "unknown-task", "unlabelled"]


def test_episode_validation_and_unique_ids():
    with pytest.raises(NarrationError, match=r"'e'.*\(T, H, W, 3\) uint8"):
        NarratorEpisode("e", "t", "x", np.zeros((3, 4, 4), np.uint8))
    with pytest.raises(NarrationError, match="2 oracle labels for 3 frames"):
        NarratorEpisode("e", "t", "x", np.zeros((3, 4, 4, 3), np.uint8), ("a", "b"))
    e = NarratorEpisode("e", "t", "x", np.zeros((1, 4, 4, 3), np.uint8), ("a",))
    with pytest.raises(NarrationError, match="unique"):
        OracleNarrator({"t": ("a",)}).narrate([e, e])


def test_episode_from_rollout_result():
    class Result:  # the fields of episode_results.EpisodeResult that narration reads
        spec = EpisodeSpec(task="cube_sort", seed=4)
        instruction = "put the green cube in the blue basket and the red cube in the orange basket"
        frames = np.zeros((2, 4, 4, 3), np.uint8)
        subtasks = ("pick up the green cube", "put the green cube in the blue basket")

    episode = episode_from_rollout(Result())
    assert episode.episode_id == "cube_sort/nominal/nominal/4"
    assert episode.oracle_labels == tuple(Result.subtasks)
    Result.frames = None
    with pytest.raises(NarrationError, match="record_frames=True"):
        episode_from_rollout(Result())


def test_majority_vote_breaks_ties_by_first_seen():
    best, counts = most_frequent([("b",), ("a",), ("a",), ("b",), ("c",)])
    assert best == ("b",)
    assert counts[("a",)] == 2


def test_factory_builds_the_oracle_by_default():
    assert isinstance(make_narrator(NarrateConfig()), OracleNarrator)
    with pytest.raises(UnknownNameError, match=r"Did you mean 'oracle'"):
        NarrateConfig(narrator="orcale")


def test_narrates_rollout_engine_results_one_label_per_replan_step():
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import run_episodes
    from vlasteer.testing.fakes import POINT_TASKS
    from vlasteer.testing.fakes import PointReachEnv
    from vlasteer.testing.fakes import PromptedPointVLA
    from vlasteer.testing.fakes import point_specs

    results = run_episodes(
        PointReachEnv(3),
        PromptedPointVLA(),
        TaskInstruction(),
        point_specs(6),
        record_frames=True,
        progress=False,
    )
    episodes = [episode_from_rollout(r) for r in results]
    narrator = OracleNarrator({name: task.subtasks for name, task in POINT_TASKS.items()})
    result = narrator.narrate(episodes)
    assert not result.failures
    for r, n in zip(results, result.narrations, strict=True):
        assert len(n.labels) == len(r.prompts)  # one per replan step
        assert list(n.labels) == r.subtasks
