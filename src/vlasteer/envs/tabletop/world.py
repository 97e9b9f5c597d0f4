"""Batched world state and physics of the tabletop: B tables stepped as one numpy program.

Each table has a gripper and K object slots. Every slot's *place* is one integer, ``parent``:
``TABLE`` (-1), ``GRIPPER`` (-2) or the index of the container slot it sits in, so an object is in
exactly one place by construction. Positions are absolute; whenever something moves (the held
object, a drawer sliding), the same displacement is propagated down the containment tree, which is
what makes nesting real (a mug carries its cube, a drawer carries its bowl).

The gripper closes over ``CLOSE_STEPS`` steps; a grasp happens on the step its opening crosses 0.5
while closing, on the nearest reachable handle or liftable object (the outermost one, so closing on a
mug that holds a cube lifts the mug with the cube). Opening past 0.5 releases: the object drops into
the innermost accepting container under its centre, or onto the table. A grasped handle constrains
the gripper to the handle's path (drawer: a straight line, microwave door: an arc), so pushing or
pulling along that path opens or closes the fixture.

The step is written over all B slots at once; the only Python loops run over the K object slots or
the (at most MAX_DEPTH) nesting levels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlasteer.envs.tabletop import objects as cat

TABLE = -1
GRIPPER = -2
MAX_DEPTH = 4
"""Deepest nesting the propagation loops resolve (table > drawer > bowl > cube needs 3)."""

MAX_SPEED = 0.035
"""World units per step at |v| = 1 (20 Hz: one table width in about 3 s)."""
CLOSE_STEPS = 4
"""Steps for the gripper to go from fully open to fully closed (and back)."""
GRASP_RADIUS = 0.07
"""How close (world units) the gripper centre must be to an object or handle for a grasp."""
TABLE_LIMIT = 1.0
"""The gripper stays within [-TABLE_LIMIT, TABLE_LIMIT] in x and y."""

# Goal kinds (the success predicate and the expert read the same encoding).
GOAL_NONE = 0
GOAL_PICK = 1
"""The gripper holds ``obj``."""
GOAL_PLACE = 2
"""``obj`` sits directly in container ``ref``."""
GOAL_RIGHT_OF = 3
"""``obj`` stands on the table just right (+x) of ``ref``."""
GOAL_CLOSE = 4
"""Fixture ``obj`` is closed."""
GOAL_OPEN = 5
"""Fixture ``obj`` is open."""
MAX_GOALS = 3

RIGHT_OF_GAP = (0.02, 0.3)
"""RIGHT_OF holds when the gap between the two footprints along +x is in this range ..."""
RIGHT_OF_DY = 0.22
"""... and the centres are within this distance along y."""


@dataclass(frozen=True)
class SlotLayout:
    """One object at reset: category, colour, position, place."""

    category: str
    colour: str
    x: float
    y: float
    parent: int = TABLE
    openness: float = 0.0
    """Fixtures only: 0 closed .. 1 open."""


def _take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[b, idx[b, ...]]`` for a (B, K, ...) array and (B, ...) indices (negatives clamped to 0)."""
    rows = np.arange(a.shape[0]).reshape((-1,) + (1,) * (idx.ndim - 1))
    return a[rows, np.maximum(idx, 0)]


class World:
    """State of B tables with K object slots each; all arrays have the batch axis first."""

    def __init__(self, num_envs: int, num_slots: int) -> None:
        B, K = num_envs, num_slots
        self.B, self.K = B, K
        self.active = np.zeros((B, K), bool)
        self.category = np.zeros((B, K), np.int64)
        self.colour = np.zeros((B, K), np.int64)
        self.pos = np.zeros((B, K, 2))
        self.parent = np.full((B, K), TABLE, np.int64)
        self.openness = np.zeros((B, K))
        """Fixtures: 0 closed .. 1 open (0 for everything else)."""
        self.base = np.zeros((B, K, 2))
        """Fixtures: the closed position (a drawer slides out from it, a door hinges on it)."""
        self.gripper = np.zeros((B, 2))
        self.opening = np.ones(B)
        """0 closed .. 1 open; stops at the held object's width."""
        self.closing = np.zeros(B, bool)
        """The last grip command was "close"."""
        self.held = np.full(B, -1, np.int64)
        """Slot of the held object, or -1."""
        self.handle = np.full(B, -1, np.int64)
        """Slot of the fixture whose handle the gripper holds, or -1."""
        self.velocity = np.zeros((B, 2))
        """Last commanded velocity (-1..1), part of the proprioceptive state."""
        self.goal_kind = np.zeros((B, MAX_GOALS), np.int64)
        self.goal_obj = np.zeros((B, MAX_GOALS), np.int64)
        self.goal_ref = np.zeros((B, MAX_GOALS), np.int64)

    # ----------------------------------------------------------------- reset (per slot, not hot)
    def load(
        self,
        i: int,
        slots: list[SlotLayout],
        gripper: tuple[float, float],
        goals: list[tuple[int, int, int]],
    ) -> None:
        """Reset table ``i`` to a layout; ``goals`` are (kind, obj slot, ref slot) triples."""
        if len(slots) > self.K:
            raise ValueError(f"layout has {len(slots)} objects but the world has {self.K} slots")
        if len(goals) > MAX_GOALS:
            raise ValueError(f"at most {MAX_GOALS} goals per task, got {len(goals)}")
        self.active[i] = False
        self.category[i] = 0
        self.colour[i] = 0
        self.pos[i] = 0.0
        self.parent[i] = TABLE
        self.openness[i] = 0.0
        self.base[i] = 0.0
        for k, s in enumerate(slots):
            c = cat.CATEGORY_INDEX[s.category]
            self.active[i, k] = True
            self.category[i, k] = c
            self.colour[i, k] = cat.COLOUR_INDEX[s.colour]
            self.base[i, k] = (s.x, s.y)
            self.parent[i, k] = s.parent
            self.openness[i, k] = s.openness
        self.pos[i] = self.base[i]
        drawer = self.active[i] & (cat.FIXTURE[self.category[i]] == cat.FIXTURE_DRAWER)
        self.pos[i, drawer, 1] -= cat.DRAWER_TRAVEL * self.openness[i, drawer]
        self.gripper[i] = gripper
        self.opening[i] = 1.0
        self.closing[i] = False
        self.held[i] = -1
        self.handle[i] = -1
        self.velocity[i] = 0.0
        self.goal_kind[i] = GOAL_NONE
        self.goal_obj[i] = 0
        self.goal_ref[i] = 0
        for g, (kind, obj, ref) in enumerate(goals):
            self.goal_kind[i, g] = kind
            self.goal_obj[i, g] = obj
            self.goal_ref[i, g] = ref

    # ----------------------------------------------------------------- derived geometry
    def fixture_kind(self) -> np.ndarray:
        """(B, K) FIXTURE_* of each slot."""
        return np.where(self.active, cat.FIXTURE[self.category], cat.FIXTURE_NONE)

    def handle_pos(self) -> np.ndarray:
        """(B, K, 2) handle position of every fixture slot (meaningless for other slots)."""
        kind = self.fixture_kind()
        drawer = self.pos + np.array([0.0, cat.DRAWER_HANDLE_OFFSET])
        angle = -self.openness * cat.MICROWAVE_DOOR_OPEN_ANGLE
        hinge = self.base + np.array(cat.MICROWAVE_HINGE)
        door = np.stack([np.cos(angle), np.sin(angle)], axis=-1) * (0.92 * cat.MICROWAVE_DOOR_LENGTH)
        micro = hinge + door
        return np.where((kind == cat.FIXTURE_DRAWER)[..., None], drawer, micro)

    def depth(self) -> np.ndarray:
        """(B, K) nesting depth: 0 on the table or in the gripper, 1 inside a container on the table, ..."""
        d = np.zeros((self.B, self.K), np.int64)
        inside = self.parent >= 0
        for _ in range(MAX_DEPTH):
            d = np.where(inside, _take(d, self.parent) + 1, 0)
        return d

    def carried_by(self, roots: np.ndarray) -> np.ndarray:
        """(B, K) bool: slot is ``roots[b]`` (-1: none) or nested, at any depth, inside it."""
        k = np.arange(self.K)
        mask = (k[None] == roots[:, None]) & (roots[:, None] >= 0)
        for _ in range(MAX_DEPTH):
            mask = mask | ((self.parent >= 0) & _take(mask, self.parent))
        return mask

    def _propagate(self, delta: np.ndarray) -> np.ndarray:
        """Own displacements (B, K, 2) -> displacements including every ancestor's."""
        eff = delta
        inside = (self.parent >= 0)[..., None]
        for _ in range(MAX_DEPTH):
            eff = delta + np.where(inside, _take(eff, self.parent), 0.0)
        return eff

    def num_contents(self) -> np.ndarray:
        """(B, K) how many objects sit directly in each slot."""
        k = np.arange(self.K)
        return ((self.parent[:, None, :] == k[None, :, None]) & self.active[:, None, :]).sum(-1)

    # ----------------------------------------------------------------- physics
    def step(self, actions: np.ndarray, live: np.ndarray) -> None:
        """Advance every ``live`` (B,) table by one 20 Hz step under ``actions`` (B, 3) in [-1, 1]."""
        B = self.B
        rows = np.arange(B)
        v = np.where(live[:, None], actions[:, :2].astype(np.float64), 0.0)
        close = actions[:, 2] > 0
        self.velocity = np.where(live[:, None], v, self.velocity)

        # Motion. A held handle constrains the gripper to the fixture's path.
        target = np.clip(self.gripper + v * MAX_SPEED, -TABLE_LIMIT, TABLE_LIMIT)
        on_handle = live & (self.handle >= 0)
        if on_handle.any():
            target = self._move_fixture(target, on_handle)
        move = np.where(live[:, None], target - self.gripper, 0.0)
        self.gripper = self.gripper + move
        held = live & (self.held >= 0)
        own = np.zeros((B, self.K, 2))
        own[rows[held], self.held[held]] = move[held]
        self.pos = self.pos + self._propagate(own)

        # Gripper fingers.
        before = self.opening.copy()
        width = np.where(self.held >= 0, cat.GRASP_WIDTH[self.category[rows, np.maximum(self.held, 0)]], 0.0)
        width = np.where(self.handle >= 0, 0.3, width)
        goal = np.where(close, width, 1.0)
        step = 1.0 / CLOSE_STEPS
        after = before + np.clip(goal - before, -step, step)
        self.opening = np.where(live, after, before)
        self.closing = np.where(live, close, self.closing)

        free = (self.held < 0) & (self.handle < 0)
        grasp = live & close & free & (before >= 0.5) & (self.opening < 0.5)
        release = live & ~close & ~free & (before < 0.5) & (self.opening >= 0.5)
        if grasp.any():
            self._grasp(grasp)
        if release.any():
            self._release(release)

    def _move_fixture(self, target: np.ndarray, on_handle: np.ndarray) -> np.ndarray:
        """Turn the commanded gripper motion into fixture motion; returns the constrained gripper target."""
        rows = np.arange(self.B)
        f = np.maximum(self.handle, 0)
        kind = cat.FIXTURE[self.category[rows, f]]
        openness = self.openness[rows, f]
        want = target - self.gripper
        # Drawer: opening moves the handle along -y by DRAWER_TRAVEL.
        d_drawer = -want[:, 1] / cat.DRAWER_TRAVEL
        # Door: the handle moves on an arc; the tangent of increasing openness is d(handle)/d(openness).
        angle = -openness * cat.MICROWAVE_DOOR_OPEN_ANGLE
        arm = 0.92 * cat.MICROWAVE_DOOR_LENGTH
        tangent = np.stack([np.sin(angle), -np.cos(angle)], axis=-1) * arm * cat.MICROWAVE_DOOR_OPEN_ANGLE
        d_door = (want * tangent).sum(-1) / (tangent**2).sum(-1)
        d = np.where(kind == cat.FIXTURE_DRAWER, d_drawer, d_door)
        new = np.clip(openness + d, 0.0, 1.0)
        new = np.where(on_handle, new, openness)
        delta = np.zeros((self.B, self.K, 2))
        slide = on_handle & (kind == cat.FIXTURE_DRAWER)
        delta[rows[slide], f[slide], 1] = -(new - openness)[slide] * cat.DRAWER_TRAVEL
        self.pos = self.pos + self._propagate(delta)
        self.openness[rows[on_handle], f[on_handle]] = new[on_handle]
        handle = self.handle_pos()[rows, f]
        return np.where(on_handle[:, None], handle, target)

    def _grasp(self, grasp: np.ndarray) -> None:
        rows = np.arange(self.B)
        g = self.gripper[:, None, :]
        inf = np.inf
        # Handles.
        fixture = self.fixture_kind() != cat.FIXTURE_NONE
        d_handle = np.linalg.norm(self.handle_pos() - g, axis=-1)
        d_handle = np.where(fixture, d_handle, inf)
        # Liftable objects: prefer the outermost one in reach (a mug rather than the cube inside it).
        d_obj = np.linalg.norm(self.pos - g, axis=-1)
        liftable = self.active & cat.PICKABLE[self.category] & (self.parent != GRIPPER)
        reach = liftable & (d_obj <= GRASP_RADIUS + 0.5 * cat.RADIUS[self.category])
        score = np.where(reach, self.depth() * 10.0 + d_obj, inf)
        best_obj = score.argmin(1)
        has_obj = np.isfinite(score[rows, best_obj])
        best_handle = d_handle.argmin(1)
        has_handle = d_handle[rows, best_handle] <= GRASP_RADIUS
        take_handle = grasp & has_handle & (~has_obj | (d_handle[rows, best_handle] <= d_obj[rows, best_obj]))
        take_obj = grasp & has_obj & ~take_handle
        self.handle = np.where(take_handle, best_handle, self.handle)
        self.held = np.where(take_obj, best_obj, self.held)
        self.parent[rows[take_obj], best_obj[take_obj]] = GRIPPER
        # The fingers close onto the held object: the opening stops at its width.
        width = cat.GRASP_WIDTH[self.category[rows, best_obj]]
        self.opening = np.where(take_obj, np.maximum(self.opening, width), self.opening)
        self.opening = np.where(take_handle, np.maximum(self.opening, 0.3), self.opening)

    def _release(self, release: np.ndarray) -> None:
        rows = np.arange(self.B)
        self.handle = np.where(release, -1, self.handle)
        drop = release & (self.held >= 0)
        if not drop.any():
            return
        obj = np.maximum(self.held, 0)
        obj_cat = self.category[rows, obj]
        obj_pos = self.pos[rows, obj]
        carried = self.carried_by(np.where(drop, self.held, -1))
        kind = self.fixture_kind()
        # The drop test uses the object's centre against each container's footprint.
        d = np.abs(self.pos - obj_pos[:, None, :])
        r = cat.RADIUS[self.category]
        inside = (d[..., 0] <= r) & (d[..., 1] <= r)
        cap_ok = self.num_contents() < cat.CAPACITY[self.category]
        open_ok = (kind != cat.FIXTURE_DRAWER) | (self.openness >= cat.OPEN_THRESHOLD)
        accepts = cat.ACCEPTS[self.category, obj_cat[:, None]]
        ok = self.active & accepts & inside & cap_ok & open_ok & ~carried & (self.parent != GRIPPER)
        dist = np.linalg.norm(d, axis=-1)
        score = np.where(ok, self.depth() * 10.0 - dist, -np.inf)
        best = score.argmax(1)
        into = np.isfinite(score[rows, best])
        self.parent[rows[drop], obj[drop]] = np.where(into, best, TABLE)[drop]
        self.held = np.where(drop, -1, self.held)

    # ----------------------------------------------------------------- goals
    def goal_met(self) -> np.ndarray:
        """(B, MAX_GOALS) bool: each goal holds now (GOAL_NONE always holds)."""
        kind, obj, ref = self.goal_kind, self.goal_obj, self.goal_ref
        parent = _take(self.parent, obj)
        opn = _take(self.openness, obj)
        obj_pos = _take(self.pos, obj)
        ref_pos = _take(self.pos, ref)
        r_obj = cat.RADIUS[_take(self.category, obj)]
        r_ref = cat.RADIUS[_take(self.category, ref)]
        gap = obj_pos[..., 0] - ref_pos[..., 0] - r_obj - r_ref
        right = (
            (parent == TABLE)
            & (gap >= RIGHT_OF_GAP[0])
            & (gap <= RIGHT_OF_GAP[1])
            & (np.abs(obj_pos[..., 1] - ref_pos[..., 1]) <= RIGHT_OF_DY)
        )
        return np.select(
            [
                kind == GOAL_NONE,
                kind == GOAL_PICK,
                kind == GOAL_PLACE,
                kind == GOAL_RIGHT_OF,
                kind == GOAL_CLOSE,
                kind == GOAL_OPEN,
            ],
            [
                True,
                self.held[:, None] == obj,
                parent == ref,
                right,
                opn <= cat.CLOSED_THRESHOLD,
                opn >= cat.OPEN_THRESHOLD,
            ],
            default=False,
        )

    def success(self) -> np.ndarray:
        """(B,) bool: every goal of the table's task holds."""
        return self.goal_met().all(1)

    def proprio(self) -> np.ndarray:
        """(B, 6) float32 proprioceptive state: gripper x, y, opening, closing command, last vx, vy."""
        return np.concatenate(
            [self.gripper, self.opening[:, None], self.closing[:, None], self.velocity], axis=1
        ).astype(np.float32)
