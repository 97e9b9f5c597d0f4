"""Demonstrations for behaviour cloning: shapes, chunks, prompts, withheld subtask data."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import collect_demos
from vlasteer.envs.tabletop import get_task
from vlasteer.errors import ConfigError


@pytest.fixture(scope="module")
def demos():
    specs = [EpisodeSpec(task=t, seed=s) for t in ("cube_sort", "microwave") for s in range(2)]
    return collect_demos(
        specs, prompt_mode="subtask", horizon=10, record_every=5, config=TabletopConfig(image_size=32)
    )


def test_arrays_line_up(demos):
    N = len(demos["prompt"])
    assert demos["agent_image"].shape == (N, 32, 32, 3)
    assert demos["agent_image"].dtype == np.uint8
    assert demos["wrist_image"].shape == (N, 32, 32, 3)
    assert demos["state"].shape == (N, 6)
    assert demos["state"].dtype == np.float32
    assert demos["actions"].shape == (N, 10, 3)
    assert demos["actions"].dtype == np.float32
    for key in ("episode", "step", "usable", "subtask_prompt"):
        assert demos[key].shape == (N,)
    assert len(demos["task"]) == N
    assert demos["episode_success"].all()
    assert demos["usable"].all()
    assert np.all(np.abs(demos["actions"]) <= 1.0)
    # One row every 5 steps of every episode.
    for e, length in enumerate(demos["episode_length"]):
        steps = demos["step"][demos["episode"] == e]
        np.testing.assert_array_equal(steps, np.arange(0, length, 5))


def test_chunks_are_the_executed_actions_padded_with_a_stop(demos):
    ep = demos["episode"]
    step = demos["step"]
    e0 = ep == 0
    rows = np.nonzero(e0)[0]
    # Consecutive rows 5 steps apart overlap by 5 actions.
    np.testing.assert_array_equal(demos["actions"][rows[0], 5:], demos["actions"][rows[1], :5])
    last = rows[-1]
    length = demos["episode_length"][0]
    past = step[last] + np.arange(10) >= length
    assert past.any()
    assert np.all(demos["actions"][last][past][:, :2] == 0.0), "padding does not move"


def test_subtask_prompts_except_where_withheld(demos):
    sort_rows = [i for i, t in enumerate(demos["task"]) if t == "cube_sort"]
    micro_rows = [i for i, t in enumerate(demos["task"]) if t == "microwave"]
    assert {demos["prompt"][i] for i in sort_rows} == set(get_task("cube_sort").subtasks)
    assert demos["subtask_prompt"][sort_rows].all()
    assert {demos["prompt"][i] for i in micro_rows} == {get_task("microwave").instruction}
    assert not demos["subtask_prompt"][micro_rows].any()


def test_failed_episodes_are_flagged_not_dropped():
    cfg = TabletopConfig(image_size=16, max_steps_scale=0.1)  # far too short to finish
    d = collect_demos([EpisodeSpec(task="cube_sort", seed=0)], horizon=4, record_every=3, config=cfg)
    assert not d["episode_success"][0]
    assert len(d["prompt"]) > 0
    assert not d["usable"].any()
    assert set(d["prompt"]) == {get_task("cube_sort").instruction}


def test_bad_arguments():
    spec = [EpisodeSpec(task="cube_sort")]
    with pytest.raises(ConfigError, match="prompt_mode"):
        collect_demos(spec, prompt_mode="narration")
    with pytest.raises(ConfigError, match="horizon"):
        collect_demos(spec, horizon=0)
    with pytest.raises(ConfigError, match="at least one"):
        collect_demos([])


def test_demos_do_not_depend_on_batching():
    specs = [EpisodeSpec(task=t, condition="lighting", seed=7) for t in ("can_basket", "bowl_drawer")]
    cfg = TabletopConfig(image_size=24)
    one = collect_demos(specs, horizon=6, record_every=7, config=cfg, batch_size=1)
    both = collect_demos(specs, horizon=6, record_every=7, config=cfg, batch_size=2)
    # Rows come grouped by batch, so compare per episode.
    for e in range(2):
        a, b = one["episode"] == e, both["episode"] == e
        for key in ("agent_image", "wrist_image", "state", "actions", "step"):
            np.testing.assert_array_equal(one[key][a], both[key][b], err_msg=key)
