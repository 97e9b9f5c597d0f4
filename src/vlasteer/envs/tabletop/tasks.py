"""The tasks of the tabletop benchmark: its scenes, its training and compose tasks, the registry.

Training tasks are modelled on the paper's hardware tasks (CubeSort, CubeMug, MarkerBlock,
Microwave) and LIBERO-10 (two objects into a basket, a mug on a plate with chips beside it, a bowl
into a drawer that is then closed). Compose tasks reuse training scenes with new object-container
pairings or an unseen order of known subtasks. Each scene holds more objects than its training
task uses, so one scene supports several instructions that need different behaviour.

Siblings: ``task_types.py`` defines scenes, goals and tasks (and words goals as instructions),
``layouts.py`` samples an episode's initial state from a task.
"""

from __future__ import annotations

import json
from importlib import resources

from vlasteer.envs.tabletop import world as w
from vlasteer.envs.tabletop.task_types import Goal
from vlasteer.envs.tabletop.task_types import Scene
from vlasteer.envs.tabletop.task_types import SceneObject
from vlasteer.envs.tabletop.task_types import Task
from vlasteer.errors import check_name

PERTURBATIONS = ("nominal", "sood1", "sood2", "sood3", "sood4")


# ---------------------------------------------------------------------------------------- scenes
SCENES: dict[str, Scene] = {
    s.name: s
    for s in (
        Scene(
            "cube_sort",
            (
                SceneObject("green cube", "cube", "green", -0.35, -0.25, 0.1),
                SceneObject("red cube", "cube", "red", 0.35, -0.25, 0.1),
                SceneObject("blue basket", "basket", "blue", -0.5, 0.5, 0.05),
                SceneObject("orange basket", "basket", "orange", 0.5, 0.5, 0.05),
            ),
            swaps=(("green cube", "red cube"), ("blue basket", "orange basket")),
        ),
        Scene(
            "cube_mug",
            (
                SceneObject("green cube", "cube", "green", -0.5, -0.25, 0.08),
                SceneObject("red cube", "cube", "red", 0.55, -0.3, 0.08),
                SceneObject("blue mug", "mug", "blue", 0.0, -0.05, 0.08),
                SceneObject("orange basket", "basket", "orange", 0.35, 0.55, 0.06),
            ),
            swaps=(("green cube", "red cube"),),
        ),
        Scene(
            "marker_block",
            (
                SceneObject("marker", "marker", "black", -0.5, -0.25, 0.08),
                SceneObject("green block", "block", "green", 0.5, -0.25, 0.08),
                SceneObject("plate", "plate", "white", 0.3, 0.45, 0.06),
                SceneObject("blue bowl", "bowl", "blue", -0.4, 0.45, 0.06),
            ),
            swaps=(("marker", "green block"), ("plate", "blue bowl")),
        ),
        Scene(
            "microwave",
            (
                SceneObject("orange bowl", "bowl", "orange", -0.45, -0.25, 0.1),
                SceneObject("microwave", "microwave", "grey", 0.35, 0.5, 0.05, openness=1.0),
                SceneObject("green mug", "mug", "green", -0.5, 0.45, 0.08),
            ),
        ),
        Scene(
            "can_basket",
            (
                SceneObject("red can", "can", "red", -0.45, -0.25, 0.1),
                SceneObject("yellow can", "can", "yellow", 0.45, -0.25, 0.1),
                SceneObject("basket", "basket", "brown", 0.0, 0.5, 0.08),
                SceneObject("blue block", "block", "blue", 0.0, -0.45, 0.1),
            ),
            swaps=(("red can", "yellow can"),),
        ),
        Scene(
            "mug_plate",
            (
                SceneObject("white mug", "mug", "white", -0.5, -0.3, 0.08),
                SceneObject("yellow mug", "mug", "yellow", 0.5, -0.3, 0.08),
                SceneObject("plate", "plate", "blue", -0.2, 0.35, 0.06),
                SceneObject("brown chips", "chips", "brown", 0.0, -0.6, 0.08),
            ),
            swaps=(("white mug", "yellow mug"),),
        ),
        Scene(
            "bowl_drawer",
            (
                SceneObject("black bowl", "bowl", "black", -0.5, -0.3, 0.08),
                SceneObject("white bowl", "bowl", "white", 0.5, -0.3, 0.08),
                SceneObject("drawer", "drawer", "brown", 0.0, 0.62, 0.05, openness=1.0),
            ),
            swaps=(("black bowl", "white bowl"),),
        ),
    )
}


def _t(
    name: str,
    scene: str,
    instruction: str,
    goals: list[tuple],
    max_steps: int,
    split: str = "train",
    vla_subtask_data: bool = True,
    description: str = "",
) -> Task:
    return Task(
        name=name,
        scene=SCENES[scene],
        instruction=instruction,
        goals=tuple(Goal(*g) for g in goals),
        max_steps=max_steps,
        split=split,
        vla_subtask_data=vla_subtask_data,
        description=description,
    )


P, R, C = w.GOAL_PLACE, w.GOAL_RIGHT_OF, w.GOAL_CLOSE

_TASKS = [
    # Training tasks.
    _t(
        "cube_sort",
        "cube_sort",
        "put the green cube in the blue basket and the red cube in the orange basket",
        [(P, "green cube", "blue basket"), (P, "red cube", "orange basket")],
        300,
        description="hardware CubeSort",
    ),
    _t(
        "cube_mug",
        "cube_mug",
        "place the green cube in the blue mug then the blue mug in the orange basket",
        [(P, "green cube", "blue mug"), (P, "blue mug", "orange basket")],
        300,
        description="hardware CubeMug: the mug must carry the cube into the basket",
    ),
    _t(
        "marker_block",
        "marker_block",
        "place the marker and the green block on the plate",
        [(P, "marker", "plate"), (P, "green block", "plate")],
        300,
        description="hardware MarkerBlock",
    ),
    _t(
        "microwave",
        "microwave",
        "place the orange bowl on top of the microwave and close the microwave door",
        [(P, "orange bowl", "microwave"), (C, "microwave")],
        300,
        vla_subtask_data=False,
        description="hardware Microwave: the VLA gets no subtask-level data for it",
    ),
    _t(
        "can_basket",
        "can_basket",
        "put both the red can and the yellow can in the basket",
        [(P, "red can", "basket"), (P, "yellow can", "basket")],
        300,
        description="LIBERO-10 task 0: two objects into the basket",
    ),
    _t(
        "mug_plate",
        "mug_plate",
        "put the white mug on the plate and the brown chips to the right of the plate",
        [(P, "white mug", "plate"), (R, "brown chips", "plate")],
        300,
        description="LIBERO-10 task 6: an object on a plate and another beside it",
    ),
    _t(
        "bowl_drawer",
        "bowl_drawer",
        "put the black bowl in the drawer and close the drawer",
        [(P, "black bowl", "drawer"), (C, "drawer")],
        300,
        description="LIBERO-10 task 3: something into a drawer, then close it",
    ),
    # Compose tasks: training scenes, unseen combinations of learned behaviours.
    _t(
        "cube_sort_swap",
        "cube_sort",
        "put the green cube in the orange basket and the red cube in the blue basket",
        [(P, "green cube", "orange basket"), (P, "red cube", "blue basket")],
        300,
        split="compose",
        description="new cube-basket pairings",
    ),
    _t(
        "cube_sort_reverse",
        "cube_sort",
        "put the red cube in the orange basket and then the green cube in the blue basket",
        [(P, "red cube", "orange basket"), (P, "green cube", "blue basket")],
        300,
        split="compose",
        description="the CubeSort subtasks in the unseen order",
    ),
    _t(
        "mug_then_cube",
        "cube_mug",
        "put the blue mug in the orange basket then the green cube in the blue mug",
        [(P, "blue mug", "orange basket"), (P, "green cube", "blue mug")],
        300,
        split="compose",
        description="CubeMug in the unseen order: the cube goes into the mug already in the basket",
    ),
    _t(
        "marker_bowl",
        "marker_block",
        "put the marker in the blue bowl and put the blue bowl on the plate",
        [(P, "marker", "blue bowl"), (P, "blue bowl", "plate")],
        300,
        split="compose",
        description="hardware MarkerBowl: nesting in the MarkerBlock scene",
    ),
    _t(
        "yellow_mug_plate",
        "mug_plate",
        "put the yellow mug on the plate and the brown chips to the right of the plate",
        [(P, "yellow mug", "plate"), (R, "brown chips", "plate")],
        300,
        split="compose",
        description="the other mug on the plate",
    ),
    _t(
        "white_bowl_drawer",
        "bowl_drawer",
        "put the white bowl in the drawer and close the drawer",
        [(P, "white bowl", "drawer"), (C, "drawer")],
        300,
        split="compose",
        description="the other bowl into the drawer",
    ),
    _t(
        "mug_plate_reverse",
        "mug_plate",
        "put the brown chips to the right of the plate and the white mug on the plate",
        [(R, "brown chips", "plate"), (P, "white mug", "plate")],
        300,
        split="compose",
        description="the MugPlate subtasks in the unseen order (added 2026-12-18: docs/tabletop.md)",
    ),
]


def _load_paraphrases() -> dict[str, dict[str, str]]:
    text = resources.files("vlasteer.envs.tabletop").joinpath("data/paraphrases.json").read_text()
    return json.loads(text)


def _build_registry() -> dict[str, Task]:
    paraphrases = _load_paraphrases()
    tasks = {}
    for t in _TASKS:
        p = paraphrases.get(t.name, {})
        if sorted(p) != ["sood1", "sood2", "sood3", "sood4"]:
            raise RuntimeError(
                f"data/paraphrases.json must give sood1..sood4 for task {t.name!r}, has {sorted(p)}"
            )
        tasks[t.name] = Task(**{**t.__dict__, "paraphrases": dict(p)})
    return tasks


TASKS: dict[str, Task] = _build_registry()
TRAIN_TASKS = tuple(n for n, t in TASKS.items() if t.split == "train")
COMPOSE_TASKS = tuple(n for n, t in TASKS.items() if t.split == "compose")


def get_task(name: str) -> Task:
    return TASKS[check_name("task", name, TASKS)]
