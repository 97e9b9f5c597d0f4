"""The shipped built-in VLA: it loads with the right metadata, samples reproducibly per row, and listens to its prompt."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from vlasteer.errors import VlasteerError
from vlasteer.vla import VLA
from vlasteer.vlas.builtin import DEFAULT_CHECKPOINT
from vlasteer.vlas.builtin import BuiltinVLA
from vlasteer.vlas.builtin import load_builtin_vla

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def vla() -> BuiltinVLA:
    return load_builtin_vla()


@pytest.fixture(scope="module")
def scene() -> tuple[dict[str, np.ndarray], list[str]]:
    """Eight real tabletop observations in the VLA's scene and their nominal instructions."""
    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop import TASKS
    from vlasteer.envs.tabletop import TabletopConfig
    from vlasteer.envs.tabletop import TabletopEnv

    names = [n for n, t in TASKS.items() if t.split == "train"]
    specs = [EpisodeSpec(task=names[i % len(names)], seed=100 + i) for i in range(8)]
    env = TabletopEnv(num_envs=8, config=TabletopConfig(image_size=64))
    env.reset(specs)
    return env.observe(), [env.info(i).instruction for i in range(8)]


def test_shipped_checkpoint_loads_with_its_metadata(vla: BuiltinVLA) -> None:
    assert DEFAULT_CHECKPOINT.is_file()
    assert DEFAULT_CHECKPOINT.stat().st_size < 10e6  # "a few MB" ships in the wheel
    assert isinstance(vla, VLA)
    assert (vla.metadata.action_horizon, vla.metadata.action_dim, vla.metadata.replan_steps) == (10, 3, 5)
    assert vla.info["summary"]["steps"] > 0  # the training summary travels with the weights


def test_chunks_have_the_metadata_shape_and_are_bounded(vla: BuiltinVLA, scene) -> None:
    obs, prompts = scene
    chunks = vla.infer(obs, prompts, noise_seeds=np.arange(8))
    assert chunks.shape == (8, 10, 3)
    assert chunks.dtype == np.float32
    assert np.isfinite(chunks).all()
    assert np.abs(chunks).max() <= 1.0


def test_same_seeds_give_identical_chunks_and_different_seeds_differ(vla: BuiltinVLA, scene) -> None:
    obs, prompts = scene
    seeds = np.arange(8, dtype=np.int64) + 7
    a = vla.infer(obs, prompts, noise_seeds=seeds)
    b = vla.infer(obs, prompts, noise_seeds=seeds)
    c = vla.infer(obs, prompts, noise_seeds=seeds + 1000)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-2  # the head is stochastic: rollouts vary across seeds
    # without seeds a fresh VLA replays the same sequence, and consecutive calls differ
    fresh1, fresh2 = load_builtin_vla(seed=3), load_builtin_vla(seed=3)
    x1 = fresh1.infer(obs, prompts)
    np.testing.assert_array_equal(x1, fresh2.infer(obs, prompts))
    assert np.abs(x1 - fresh1.infer(obs, prompts)).max() > 1e-2


def test_a_row_does_not_depend_on_its_batch(vla: BuiltinVLA, scene) -> None:
    obs, prompts = scene
    seeds = np.arange(8, dtype=np.int64) * 31
    batch = vla.infer(obs, prompts, noise_seeds=seeds)
    for i in (0, 5):
        one = vla.infer(
            {k: v[i : i + 1] for k, v in obs.items()}, prompts[i : i + 1], noise_seeds=seeds[i : i + 1]
        )
        np.testing.assert_allclose(one[0], batch[i], atol=1e-5)


def test_the_prompt_changes_the_actions(vla: BuiltinVLA, scene) -> None:
    from vlasteer.envs.tabletop import TASKS

    obs, _ = scene
    seeds = np.zeros(8, dtype=np.int64)
    instructions = sorted({t.instruction for t in TASKS.values() if t.split == "train"})
    subtasks = sorted({s for t in TASKS.values() if t.split == "train" for s in t.subtasks})
    a = vla.infer(obs, [instructions[0]] * 8, noise_seeds=seeds)
    b = vla.infer(obs, [subtasks[-1]] * 8, noise_seeds=seeds)
    # same images, state and noise: only the language differs
    assert np.abs(a - b).mean() > 0.05


def test_bad_inputs_get_clear_errors(vla: BuiltinVLA, scene) -> None:
    obs, prompts = scene
    with pytest.raises(VlasteerError, match="one prompt per observation"):
        vla.infer(obs, prompts[:3])
    with pytest.raises(VlasteerError, match="missing"):
        vla.infer({"state": obs["state"]}, prompts)
    with pytest.raises(VlasteerError, match="image_size"):
        vla.infer({**obs, "agent_image": obs["agent_image"][:, :32, :32]}, prompts)
    with pytest.raises(VlasteerError, match="noise_seeds"):
        vla.infer(obs, prompts, noise_seeds=np.arange(3))
    with pytest.raises(VlasteerError, match="train-vla"):
        load_builtin_vla("/nonexistent/vla.pt")


def test_read_only_frames_give_the_same_chunks_without_a_warning(vla: BuiltinVLA, scene) -> None:
    """Frames decoded from the wire are read-only; the VLA copies them rather than warn on every call."""
    obs, prompts = scene
    frozen = {k: v.copy() for k, v in obs.items()}
    for v in frozen.values():
        v.setflags(write=False)
    seeds = np.arange(len(prompts))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = vla.infer(frozen, prompts, noise_seeds=seeds)
    np.testing.assert_array_equal(got, vla.infer(obs, prompts, noise_seeds=seeds))
