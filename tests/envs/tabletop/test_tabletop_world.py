"""Physics invariants of the tabletop world: one place per object, nesting, grasping, fixtures."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TASKS
from vlasteer.envs.tabletop import ScriptedExpert
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.envs.tabletop import world as w
from vlasteer.envs.tabletop.objects import CLOSED_THRESHOLD
from vlasteer.envs.tabletop.objects import OPEN_THRESHOLD

LONG = TabletopConfig(max_steps_scale=10)
"""Scripted multi-instruction sequences below run longer than one episode's step budget."""


def _place_count(wd: w.World) -> np.ndarray:
    """(B, K): in how many places each active object is (table, gripper, some container)."""
    on_table = wd.parent == w.TABLE
    in_gripper = wd.held[:, None] == np.arange(wd.K)[None]
    in_container = wd.parent >= 0
    return on_table.astype(int) + in_gripper + in_container


def _check_one_place(wd: w.World) -> None:
    count = _place_count(wd)
    assert np.all(count[wd.active] == 1), "an object is in zero or several places"
    # The held object and parent == GRIPPER agree both ways.
    assert np.all((wd.parent == w.GRIPPER).sum(1) == (wd.held >= 0))
    # Containers hold active objects only, never themselves, and never more than their capacity.
    assert np.all(wd.parent != np.arange(wd.K)[None])
    inside = wd.parent >= 0
    assert np.all(np.take_along_axis(wd.active, np.maximum(wd.parent, 0), 1)[inside])
    from vlasteer.envs.tabletop.objects import CAPACITY

    assert np.all(wd.num_contents() <= CAPACITY[wd.category])


def test_every_object_is_in_exactly_one_place_under_random_and_expert_actions():
    specs = [EpisodeSpec(task=t, condition="distractors", seed=s) for t in TASKS for s in range(2)]
    env = TabletopEnv(len(specs))
    env.reset(specs)
    rng = np.random.default_rng(0)
    expert = ScriptedExpert(noise=0.8, seed=1)
    # Odd slots act randomly (random grasps and drops anywhere), even slots follow a very noisy expert.
    random_rows = np.arange(len(specs)) % 2 == 1
    for _ in range(200):
        a = expert.act(env)
        a[random_rows] = rng.uniform(-1, 1, size=(random_rows.sum(), 3))
        env.step(a)
        _check_one_place(env.world)
    assert env.success()[~random_rows].mean() > 0.5, "the noisy expert still finishes most tasks"


def _run(env: TabletopEnv, instruction: str, steps: int = 300) -> None:
    expert = ScriptedExpert(noise=0.0)
    for _ in range(steps):
        env.step(expert.act(env, [instruction] * env.num_envs))


def test_moving_a_mug_moves_the_cube_inside_it():
    env = TabletopEnv(1, LONG)
    env.reset([EpisodeSpec(task="cube_mug", seed=0)])
    names = env.layouts[0].names
    cube, mug = names.index("green cube"), names.index("blue mug")
    _run(env, "put the green cube in the blue mug", 200)
    wd = env.world
    assert wd.parent[0, cube] == mug
    _run(env, "pick up the blue mug", 100)
    assert wd.held[0] == mug, "closing on a mug that holds a cube lifts the mug, not the cube"
    offset = wd.pos[0, cube] - wd.pos[0, mug]
    before = wd.pos[0, mug].copy()
    for _ in range(10):
        env.step(np.array([[1.0, 0.5, 1.0]], np.float32))
    assert np.linalg.norm(wd.pos[0, mug] - before) > 0.2
    np.testing.assert_allclose(wd.pos[0, cube] - wd.pos[0, mug], offset, atol=1e-9)
    assert wd.parent[0, cube] == mug, "the cube stays in the mug while the mug is carried"


def test_closing_the_drawer_carries_its_content_and_needs_the_handle():
    env = TabletopEnv(1, LONG)
    env.reset([EpisodeSpec(task="bowl_drawer", seed=1)])
    names = env.layouts[0].names
    bowl, drawer = names.index("black bowl"), names.index("drawer")
    wd = env.world
    _run(env, "put the black bowl in the drawer", 200)
    assert wd.parent[0, bowl] == drawer
    bowl_y = wd.pos[0, bowl, 1]
    assert wd.openness[0, drawer] == 1.0, "moving near the drawer without its handle does not move it"
    _run(env, "close the drawer", 200)
    assert wd.openness[0, drawer] <= CLOSED_THRESHOLD
    moved = wd.pos[0, bowl, 1] - bowl_y
    assert moved > 0.25, "the bowl rides in the drawer as it slides shut"
    assert env.success()[0]


def test_objects_only_go_into_an_open_drawer():
    env = TabletopEnv(1, LONG)
    env.reset([EpisodeSpec(task="bowl_drawer", seed=2)])
    names = env.layouts[0].names
    bowl, drawer = names.index("white bowl"), names.index("drawer")
    _run(env, "close the drawer", 150)
    assert env.world.openness[0, drawer] <= CLOSED_THRESHOLD
    # Drop the bowl over the closed drawer's footprint: it lands on the table.
    env.world.gripper[0] = env.world.pos[0, bowl]
    _run(env, "pick up the white bowl", 40)
    assert env.world.held[0] == bowl
    target = env.world.pos[0, drawer]
    for _ in range(80):
        d = (target - env.world.pos[0, bowl]) / w.MAX_SPEED
        env.step(np.array([[*np.clip(d, -1, 1), 1.0]], np.float32))
    for _ in range(5):
        env.step(np.array([[0.0, 0.0, -1.0]], np.float32))
    assert env.world.parent[0, bowl] == w.TABLE


def test_microwave_door_swings_shut_when_its_handle_is_pushed_along_the_arc():
    env = TabletopEnv(1, LONG)
    env.reset([EpisodeSpec(task="microwave", seed=0)])
    m = env.layouts[0].names.index("microwave")
    assert env.world.openness[0, m] == 1.0
    _run(env, "close the microwave door", 200)
    assert env.world.openness[0, m] <= CLOSED_THRESHOLD
    assert env.world.handle[0] == -1, "the expert lets go of the handle once the door is shut"
    assert not env.success()[0], "the bowl is not on top yet"
    _run(env, "open the microwave door", 200)
    assert env.world.openness[0, m] >= OPEN_THRESHOLD


def test_gripper_holds_at_most_one_object_and_stays_on_the_table():
    env = TabletopEnv(4)
    env.reset([EpisodeSpec(task="cube_sort", seed=s) for s in range(4)])
    for _ in range(200):
        env.step(np.tile(np.array([[1.0, 1.0, 1.0]], np.float32), (4, 1)))
    assert np.all(np.abs(env.world.gripper) <= w.TABLE_LIMIT + 1e-12)
    assert np.all((env.world.parent == w.GRIPPER).sum(1) <= 1)


@pytest.mark.parametrize("task", ["cube_sort", "microwave"])
def test_state_is_proprioception_only(task):
    env = TabletopEnv(1)
    env.reset([EpisodeSpec(task=task, seed=0)])
    state = env.observe()["state"]
    assert state.shape == (1, env.state_dim)
    assert state.dtype == np.float32
    np.testing.assert_allclose(state[0, :2], env.world.gripper[0], atol=1e-6)
    assert state[0, 2] == 1.0  # open
