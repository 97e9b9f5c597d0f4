"""Scenes, goals and tasks of the tabletop benchmark: the value types and the goal wording.

A *scene* is a set of named objects with nominal positions, per-seed jitter and left/right swaps (so
a policy has to look at the image to know where things are). A *task* is a scene plus an ordered
list of goals; its success predicate is "every goal holds", its subtasks are the pick and place
steps the goals decompose into, and its instructions are generated from the same goals, so the
task, the oracle and the scripted expert can never disagree.

Siblings: ``tasks.py`` holds the scenes and tasks themselves (the registry), ``layouts.py`` samples
an episode's initial state from a task.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field

import numpy as np

from vlasteer.envs.tabletop import world as w
from vlasteer.errors import check_name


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
