"""Tasks: registry shape, success predicates (one positive and one negative case per task)."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import COMPOSE_TASKS
from vlasteer.envs.tabletop import TASKS
from vlasteer.envs.tabletop import TRAIN_TASKS
from vlasteer.envs.tabletop import ScriptedExpert
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.envs.tabletop import get_task
from vlasteer.envs.tabletop import world as w
from vlasteer.errors import UnknownNameError


def test_registry_has_the_benchmark_the_paper_needs():
    assert len(TRAIN_TASKS) >= 6
    assert len(COMPOSE_TASKS) >= 4
    for name, task in TASKS.items():
        assert len(task.subtasks) >= 2, f"{name} must be multi-step"
        assert sorted(task.paraphrases) == ["sood1", "sood2", "sood3", "sood4"]
        assert len(set(task.paraphrases.values()) | {task.instruction}) == 5, (
            f"{name}: paraphrases must differ"
        )
        assert task.split in ("train", "compose")
    assert not TASKS["microwave"].vla_subtask_data
    assert sum(not t.vla_subtask_data for t in TASKS.values()) == 1
    # Compose tasks reuse training scenes.
    train_scenes = {TASKS[n].scene.name for n in TRAIN_TASKS}
    assert all(TASKS[n].scene.name in train_scenes for n in COMPOSE_TASKS)


def test_get_task_lists_valid_names():
    with pytest.raises(UnknownNameError, match=r"Did you mean 'cube_sort'\?.*Valid tasks: .*microwave"):
        get_task("cube_srot")


def _solve(task: str, seed: int) -> TabletopEnv:
    env = TabletopEnv(1)
    env.reset([EpisodeSpec(task=task, seed=seed)])
    expert = ScriptedExpert(noise=0.0)
    for _ in range(env.info(0).max_steps):
        if env.step(expert.act(env)).done[0]:
            break
    return env


def _undo_last_goal(env: TabletopEnv) -> None:
    """Break the last goal of slot 0 while leaving the others in place."""
    wd = env.world
    g = int((wd.goal_kind[0] != w.GOAL_NONE).sum()) - 1
    kind, obj = wd.goal_kind[0, g], wd.goal_obj[0, g]
    if kind == w.GOAL_PLACE:
        wd.parent[0, obj] = w.TABLE
    elif kind == w.GOAL_CLOSE:
        wd.openness[0, obj] = 1.0
    elif kind == w.GOAL_RIGHT_OF:
        wd.pos[0, obj, 0] = wd.pos[0, wd.goal_ref[0, g], 0] - 0.5


@pytest.mark.parametrize("task", list(TASKS))
def test_success_predicate_positive_and_negative(task):
    env = TabletopEnv(1)
    env.reset([EpisodeSpec(task=task, seed=0)])
    assert not env.success()[0], "the initial state must not already be a success"
    env = _solve(task, seed=0)
    assert env.success()[0], f"the expert's final state must satisfy {task}"
    assert env.done[0]
    _undo_last_goal(env)
    assert not env.success()[0], "with the last goal undone the task is not done"


def test_the_prompt_matters_same_scene_different_goal():
    """Sorting the cubes the compose way does not solve the training task, and vice versa."""
    env = _solve("cube_sort_swap", seed=4)
    assert env.success()[0]
    names = env.layouts[0].names
    wd = env.world
    assert wd.parent[0, names.index("green cube")] == names.index("orange basket")
    # The same final state judged by cube_sort's goals.
    trained = get_task("cube_sort")
    for g, goal in enumerate(trained.goals):
        wd.goal_kind[0, g] = goal.kind
        wd.goal_obj[0, g] = names.index(goal.obj)
        wd.goal_ref[0, g] = names.index(goal.ref)
    assert not wd.success()[0]


@pytest.mark.parametrize("task", ["cube_mug", "mug_plate_reverse"])
def test_subtask_oracle_walks_through_the_decomposition_in_order(task):
    env = TabletopEnv(1)
    env.reset([EpisodeSpec(task=task, seed=0)])
    expert = ScriptedExpert(noise=0.0)
    seen = [env.current_subtask()[0]]
    while not env.done[0]:
        env.step(expert.act(env))
        if env.current_subtask()[0] != seen[-1]:
            seen.append(env.current_subtask()[0])
    assert seen == list(get_task(task).subtasks)


def test_a_reversed_compose_task_is_its_training_task_in_the_unseen_order():
    for compose, trained in (("cube_sort_reverse", "cube_sort"), ("mug_plate_reverse", "mug_plate")):
        c, t = get_task(compose), get_task(trained)
        assert c.split == "compose"
        assert c.scene == t.scene
        assert set(c.goals) == set(t.goals)
        assert c.goals != t.goals
        assert c.subtasks[:2] == t.subtasks[2:]


def test_initial_states_vary_with_the_seed():
    env = TabletopEnv(16)
    env.reset([EpisodeSpec(task="cube_sort", seed=s) for s in range(16)])
    names = env.layouts[0].names
    green, red = names.index("green cube"), names.index("red cube")
    left = env.world.pos[:, green, 0] < env.world.pos[:, red, 0]
    assert 0 < left.sum() < 16, "cube sides swap across seeds"
    assert len(np.unique(env.world.pos[:, green, 0].round(6))) == 16


def test_distractors_keep_clear_of_fixtures_and_task_objects():
    from vlasteer.envs.tabletop import CONDITIONS
    from vlasteer.envs.tabletop.layouts import make_layout
    from vlasteer.envs.tabletop.objects import CATEGORY_INDEX
    from vlasteer.envs.tabletop.objects import RADIUS

    def radius(slot) -> float:
        return RADIUS[CATEGORY_INDEX[slot.category]]

    cond = CONDITIONS["viewpoint_distractors"]
    for name in ("bowl_drawer", "microwave", "mug_plate"):
        task = get_task(name)
        n = len(task.scene.objects)
        for seed in range(30):
            layout = make_layout(task, cond, seed)
            assert len(layout.slots) == n + cond.num_distractors
            for d in layout.slots[n:]:
                for s in layout.slots[:n]:
                    assert np.hypot(d.x - s.x, d.y - s.y) > radius(d) + radius(s)
