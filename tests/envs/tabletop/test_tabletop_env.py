"""The VecEnv contract: shapes, names, bad input, determinism and batch equivalence."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.environment import SubtaskOracle
from vlasteer.environment import VecEnv
from vlasteer.envs.tabletop import CONDITIONS
from vlasteer.envs.tabletop import TASKS
from vlasteer.envs.tabletop import InvalidActionError
from vlasteer.envs.tabletop import ScriptedExpert
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import VlasteerError


def _specs(n: int) -> list[EpisodeSpec]:
    tasks, conds = list(TASKS), list(CONDITIONS)
    return [
        EpisodeSpec(
            task=tasks[i % len(tasks)], condition=conds[i % len(conds)], seed=100 + i, perturbation="sood2"
        )
        for i in range(n)
    ]


def test_implements_the_seams_and_observation_contract():
    env = TabletopEnv(3, TabletopConfig(image_size=48))
    assert isinstance(env, VecEnv)
    assert isinstance(env, SubtaskOracle)
    env.reset(_specs(3))
    obs = env.observe()
    assert obs["agent_image"].shape == (3, 48, 48, 3)
    assert obs["agent_image"].dtype == np.uint8
    assert obs["wrist_image"].shape == (3, 48, 48, 3)
    assert obs["wrist_image"].dtype == np.uint8
    assert obs["state"].shape == (3, env.state_dim)
    assert obs["state"].dtype == np.float32
    assert env.observe([2])["agent_image"].shape == (1, 48, 48, 3)
    info = env.info(1)
    assert info.instruction == TASKS[info.spec.task].paraphrases["sood2"]
    assert info.max_steps == TASKS[info.spec.task].max_steps
    assert info.wait_steps == 0
    assert env.action_dim == 3


@pytest.mark.parametrize(
    ("field", "value", "kind"),
    [
        ("task", "cube_sorting", "task"),
        ("condition", "viewpoints", "condition"),
        ("perturbation", "sood9", "perturbation"),
    ],
)
def test_unknown_names_list_the_valid_ones(field, value, kind):
    env = TabletopEnv(1)
    spec = EpisodeSpec(**{"task": "cube_sort", field: value})
    with pytest.raises(UnknownNameError, match=rf"unknown {kind} '{value}'.*Valid {kind}s: "):
        env.reset([spec])
    assert env.done.all(), "a rejected reset leaves every slot as it was"


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        (np.zeros((2, 2)), "shape"),
        (np.zeros((3, 3)), "shape"),
        (np.array([[0.0, np.nan, 0.0], [0, 0, 0]]), "NaN"),
        (np.array([[0.0, 0.0, 0.0], [np.inf, 0, 0]]), "NaN or inf"),
        (np.array([[0.0, 1.5, 0.0], [0, 0, 0]]), r"\[-1, 1\]"),
    ],
)
def test_invalid_actions_get_a_clear_error(actions, message):
    env = TabletopEnv(2)
    env.reset(_specs(2))
    with pytest.raises(InvalidActionError, match=message):
        env.step(actions)
    assert issubclass(InvalidActionError, ValueError)
    assert issubclass(InvalidActionError, VlasteerError)
    env.step(np.full((2, 3), 1.0 + 1e-7))  # within tolerance


def test_bad_config_and_reset_arguments():
    with pytest.raises(ConfigError, match="image_size"):
        TabletopConfig(image_size=4)
    env = TabletopEnv(2)
    with pytest.raises(VlasteerError, match="one spec per slot"):
        env.reset(_specs(1))
    with pytest.raises(VlasteerError, match="distinct slots"):
        env.reset(_specs(2), env_ids=[0, 5])
    with pytest.raises(VlasteerError, match="reset"):
        env.info(0)


def _rollout(env: TabletopEnv, steps: int, expert_seed: int = 7):
    expert = ScriptedExpert(noise=0.5, seed=expert_seed)
    frames, flags = [], []
    for t in range(steps):
        if t % 10 == 0:
            frames.append(env.observe())
        res = env.step(expert.act(env))
        flags.append((res.done.copy(), res.success.copy()))
    return frames, flags


def test_deterministic_given_seeds():
    runs = []
    for _ in range(2):
        env = TabletopEnv(6)
        env.reset(_specs(6))
        runs.append(_rollout(env, 60))
    (f1, d1), (f2, d2) = runs
    for a, b in zip(f1, f2, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    for (a_done, a_succ), (b_done, b_succ) in zip(d1, d2, strict=True):
        np.testing.assert_array_equal(a_done, b_done)
        np.testing.assert_array_equal(a_succ, b_succ)


def test_batch_of_n_equals_n_batches_of_one():
    n, steps = 5, 60
    specs = _specs(n)
    env = TabletopEnv(n)
    env.reset(specs)
    batched, batched_flags = _rollout(env, steps)
    for i, spec in enumerate(specs):
        single = TabletopEnv(1)
        single.reset([spec])
        frames, flags = _rollout(single, steps)
        for fb, fs in zip(batched, frames, strict=True):
            for k in fb:
                np.testing.assert_array_equal(fb[k][i], fs[k][0], err_msg=f"slot {i} {k}")
        for (bd, bs), (sd, ss) in zip(batched_flags, flags, strict=True):
            assert bd[i] == sd[0]
            assert bs[i] == ss[0]


def test_slots_reset_independently_and_finished_slots_stay_put():
    env = TabletopEnv(2)
    env.reset(_specs(2))
    expert = ScriptedExpert(noise=0.0)
    while not env.done[0]:
        env.step(expert.act(env))
    frozen = env.world.pos[0].copy()
    env.step(np.ones((2, 3), np.float32))
    np.testing.assert_array_equal(env.world.pos[0], frozen)
    other = env.world.pos[1].copy()
    env.reset([EpisodeSpec(task="microwave", seed=9)], env_ids=[0])
    assert not env.done[0]
    assert env.t[0] == 0
    np.testing.assert_array_equal(env.world.pos[1], other)


def test_conditions_change_the_agent_view_not_the_task():
    specs = [EpisodeSpec(task="cube_sort", condition=c, seed=3) for c in CONDITIONS]
    env = TabletopEnv(len(specs))
    env.reset(specs)
    img = env.observe()["agent_image"].astype(int)
    nominal = img[0]
    for i, c in enumerate(CONDITIONS):
        if c != "nominal":
            assert np.abs(img[i] - nominal).mean() > 5, f"{c} must look different from nominal"
    names = env.layouts[0].names
    n_task = len(TASKS["cube_sort"].scene.objects)
    for i, c in enumerate(CONDITIONS):
        assert env.layouts[i].names[:n_task] == names[:n_task]
        assert (len(env.layouts[i].names) > n_task) == (CONDITIONS[c].num_distractors > 0)


def test_render_shows_the_objects_where_they_are():
    """A cube's colour appears in the agent image at its projected pixel (nominal camera)."""
    env = TabletopEnv(1, TabletopConfig(image_size=64))
    env.reset([EpisodeSpec(task="cube_sort", seed=0)])
    names = env.layouts[0].names
    x, y = env.world.pos[0, names.index("red cube")]
    col = int((x + 1.0) / 2.0 * 64)
    row = int((1.0 - y) / 2.0 * 64)
    pixel = env.observe()["agent_image"][0, row, col].astype(int)
    red, green, blue = pixel
    assert red > 150, pixel
    assert green < 100, pixel
    assert blue < 100, pixel


def test_both_rasteriser_paths_draw_the_same_pixels(monkeypatch):
    """Few views share one window per object, many use one per primitive: same image either way."""
    from vlasteer.envs.tabletop import render

    env = TabletopEnv(6)
    env.reset(_specs(6))
    _rollout(env, 30)
    monkeypatch.setattr(render, "GROUP_MAX_VIEWS", 1000)
    grouped = env.observe()
    monkeypatch.setattr(render, "GROUP_MAX_VIEWS", 0)
    single = env.observe()
    for key in grouped:
        np.testing.assert_array_equal(grouped[key], single[key], err_msg=key)
