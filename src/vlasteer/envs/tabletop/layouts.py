"""Episode layouts of the tabletop benchmark: one episode's initial state, sampled from its task.

``make_layout`` jitters and swaps the scene's objects, adds the condition's novel distractors where
they keep clear of the task's objects and fixtures, and places the gripper and the camera; it is a
function of task, condition and seed only (``episode_rng``), never of batching.

Siblings: ``task_types.py`` defines ``Task`` and its scene, ``tasks.py`` registers the tasks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlasteer.envs.tabletop import objects as cat
from vlasteer.envs.tabletop import world as w
from vlasteer.envs.tabletop.conditions import Condition
from vlasteer.envs.tabletop.task_types import Task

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
