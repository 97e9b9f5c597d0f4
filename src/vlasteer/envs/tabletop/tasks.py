"""Scenes and tasks of the tabletop benchmark.

A *scene* is a set of named objects with nominal positions, per-seed jitter and left/right swaps (so
a policy has to look at the image to know where things are). A *task* is a scene plus an ordered
list of goals; its success predicate is "every goal holds", its subtasks are the pick and place
steps the goals decompose into, and its instructions are generated from the same goals, so the
task, the oracle and the scripted expert can never disagree.

Training tasks are modelled on the paper's hardware tasks (CubeSort, CubeMug, MarkerBlock,
Microwave) and LIBERO-10 (two objects into a basket, a mug on a plate with chips beside it, a bowl
into a drawer that is then closed). Compose tasks reuse training scenes with new object-container
pairings or an unseen order of known subtasks. Each scene holds more objects than its training
task uses, so one scene supports several instructions that need different behaviour.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from dataclasses import field
from importlib import resources

import numpy as np

from vlasteer.envs.tabletop import objects as cat
from vlasteer.envs.tabletop import world as w
from vlasteer.envs.tabletop.conditions import Condition
from vlasteer.errors import check_name

PERTURBATIONS = ("nominal", "sood1", "sood2", "sood3", "sood4")


@dataclass(frozen=True)
class SceneObject:
    name: str
    """How instructions refer to it, e.g. "green cube" (unique within the scene)."""
    category: str
    colour: str
    x: float
    y: float
    jitter: float = 0.06
    """Uniform per-seed jitter of x and y, world units."""
    openness: float = 0.0
    """Fixtures: initial openness."""


@dataclass(frozen=True)
class Scene:
    name: str
    objects: tuple[SceneObject, ...]
    swaps: tuple[tuple[str, str], ...] = ()
    """Pairs of objects whose positions swap with probability 1/2 per seed."""

    def index(self, name: str) -> int:
        names = [o.name for o in self.objects]
        return names.index(check_name(f"object in scene {self.name!r}", name, names))


@dataclass(frozen=True)
class Goal:
    kind: int
    """world.GOAL_PLACE, GOAL_RIGHT_OF, GOAL_CLOSE, ..."""
    obj: str
    ref: str = ""


def _prep(container_category: str) -> str:
    return {"plate": "on", "microwave": "on top of"}.get(container_category, "in")


def goal_instruction(scene: Scene, goal: Goal) -> str:
    """The canonical instruction for achieving one goal (the last subtask of that goal)."""
    if goal.kind == w.GOAL_PICK:
        return f"pick up the {goal.obj}"
    if goal.kind == w.GOAL_PLACE:
        ref = scene.objects[scene.index(goal.ref)]
        return f"put the {goal.obj} {_prep(ref.category)} the {goal.ref}"
    if goal.kind == w.GOAL_RIGHT_OF:
        return f"put the {goal.obj} to the right of the {goal.ref}"
    fixture = scene.objects[scene.index(goal.obj)]
    verb = "close" if goal.kind == w.GOAL_CLOSE else "open"
    return f"{verb} the microwave door" if fixture.category == "microwave" else f"{verb} the {goal.obj}"


def goal_subtasks(scene: Scene, goal: Goal) -> tuple[str, ...]:
    """Subtask instructions for one goal: pick then place for moves, one step for a fixture."""
    if goal.kind in (w.GOAL_PLACE, w.GOAL_RIGHT_OF):
        return (f"pick up the {goal.obj}", goal_instruction(scene, goal))
    return (goal_instruction(scene, goal),)


@dataclass(frozen=True)
class Task:
    name: str
    scene: Scene
    instruction: str
    """The nominal instruction (what the VLA is trained on)."""
    goals: tuple[Goal, ...]
    max_steps: int
    split: str
    """"train" (the VLA and LFP are trained on it) or "compose" (unseen recombination)."""
    vla_subtask_data: bool = True
    """False: the VLA never sees this task's subtask instructions (the paper's Microwave)."""
    paraphrases: dict[str, str] = field(default_factory=dict)
    """sood1..sood4 -> paraphrased instruction."""
    description: str = ""

    @property
    def subtasks(self) -> tuple[str, ...]:
        return tuple(s for g in self.goals for s in goal_subtasks(self.scene, g))

    def instruction_for(self, perturbation: str) -> str:
        if perturbation == "nominal":
            return self.instruction
        return self.paraphrases[check_name("perturbation", perturbation, ("nominal", *self.paraphrases))]

    def success(self, world: w.World) -> np.ndarray:
        """(B,) bool success predicate, for tables loaded with this task's goals."""
        return world.success()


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


# ---------------------------------------------------------------------------------------- layouts
# Novel distractors: (category, colour) pairs that appear in no scene.
DISTRACTORS: tuple[tuple[str, str], ...] = (
    ("cube", "purple"),
    ("can", "pink"),
    ("chips", "cyan"),
    ("block", "yellow"),
    ("mug", "grey"),
    ("bowl", "purple"),
    ("marker", "pink"),
)


@dataclass(frozen=True)
class Layout:
    """One episode's initial state, ready for ``World.load``, plus the names of its slots."""

    slots: list[w.SlotLayout]
    names: list[str]
    gripper: tuple[float, float]
    goals: list[tuple[int, int, int]]
    camera_rotation: float
    """Radians."""
    camera_zoom: float
    camera_center: tuple[float, float]


def _keep_clear(slot: w.SlotLayout) -> list[tuple[np.ndarray, float]]:
    """Discs (centre, radius) a distractor must not overlap: the object, and a fixture's moving parts."""
    c = cat.CATEGORIES[cat.CATEGORY_INDEX[slot.category]]
    base = np.array([slot.x, slot.y])
    if c.fixture == cat.FIXTURE_DRAWER:  # the cabinet, and the drawer pulled fully out
        return [(base, 0.28), (base - np.array([0.0, cat.DRAWER_TRAVEL + 0.05]), 0.28)]
    if c.fixture == cat.FIXTURE_MICROWAVE:  # the body, and the quarter circle the door sweeps
        hinge = base + np.array(cat.MICROWAVE_HINGE)
        return [(base, 0.3), (hinge + np.array([0.17, -0.17]), 0.32)]
    return [(base, c.radius)]


def episode_rng(task: str, condition: str, seed: int) -> np.random.Generator:
    """The per-episode generator: a function of the spec only, never of batching."""
    key = [int(b) for b in f"{task}|{condition}".encode()]
    return np.random.default_rng([seed & 0xFFFFFFFF, seed >> 32 & 0xFFFFFFFF, *key])


def make_layout(task: Task, condition: Condition, seed: int) -> Layout:
    """Sample the initial state of one episode (deterministic in task, condition and seed)."""
    rng = episode_rng(task.name, condition.name, seed)
    scene = task.scene
    xy = {o.name: np.array([o.x, o.y]) for o in scene.objects}
    for a, b in scene.swaps:
        if rng.random() < 0.5:
            xy[a], xy[b] = xy[b].copy(), xy[a].copy()
    slots, names = [], []
    for o in scene.objects:
        p = xy[o.name] + rng.uniform(-o.jitter, o.jitter, size=2)
        slots.append(w.SlotLayout(o.category, o.colour, float(p[0]), float(p[1]), openness=o.openness))
        names.append(o.name)
    placed = [disc for s in slots for disc in _keep_clear(s)]
    placed.append((np.array([0.0, -0.72]), 0.12))  # where the gripper starts
    for g in task.goals:
        if g.kind == w.GOAL_RIGHT_OF:  # where the object must be put down
            ref = slots[scene.index(g.ref)]
            gap = cat.RADIUS[cat.CATEGORY_INDEX[ref.category]] + 0.25
            placed.append((np.array([ref.x + gap, ref.y]), 0.15))
    if condition.num_distractors:
        order = rng.permutation(len(DISTRACTORS))[: condition.num_distractors]
        for i in order:
            category, colour = DISTRACTORS[i]
            r = cat.RADIUS[cat.CATEGORY_INDEX[category]]
            for _ in range(200):
                p = rng.uniform(-0.85, 0.85, size=2)
                if all(np.linalg.norm(p - q) > r + rq + 0.04 for q, rq in placed):
                    break
            else:  # crowded: leave it out rather than overlap a task object
                continue
            placed.append((p, r))
            slots.append(w.SlotLayout(category, colour, float(p[0]), float(p[1])))
            names.append(f"{colour} {category}")
    gripper = (float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.8, -0.65)))
    goals = []
    for g in task.goals:
        obj = scene.index(g.obj)
        ref = scene.index(g.ref) if g.ref else 0
        goals.append((g.kind, obj, ref))
    j = condition.camera_jitter
    rot = np.deg2rad(condition.camera_rotation_deg + rng.uniform(-j, j))
    off = np.array(condition.camera_offset) + rng.uniform(-j, j, size=2) / 100.0
    return Layout(
        slots=slots,
        names=names,
        gripper=gripper,
        goals=goals,
        camera_rotation=float(rot),
        camera_zoom=float(condition.camera_zoom),
        camera_center=(float(off[0]), float(off[1])),
    )
