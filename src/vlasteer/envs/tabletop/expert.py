"""Scripted expert: a noisy waypoint controller that solves any task or subtask instruction.

The controller is reactive: each step it reads the simulator state, finds the first goal that does
not hold yet and moves towards that goal's next waypoint (the object to grasp, the drop point over
the container, the fixture handle, the handle's closed position), closing or opening the gripper
when it gets there. Because it keeps no memory, it recovers from its own mistakes (a missed grasp,
a drop beside the basket) by simply trying again.

Noise is twofold: a per-episode, per-goal offset of every waypoint (so grasps and drops are
imprecise, sometimes failing) and per-step Gaussian velocity noise. Both are a hash of (expert seed,
episode spec, step), so results do not depend on how episodes are batched.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from vlasteer.envs.tabletop import objects as cat
from vlasteer.envs.tabletop import world as w
from vlasteer.envs.tabletop.instructions import parse
from vlasteer.errors import ConfigError

if TYPE_CHECKING:
    from vlasteer.envs.tabletop.env import TabletopEnv

GRASP_TOL = 0.02
"""Distance at which the expert stops and closes on an object or handle."""
DROP_TOL = 0.03
"""Distance at which the expert opens over the drop point."""
RIGHT_OF_GAP = 0.12
"""Gap the expert leaves between an object and the one it must stand right of."""
_MASK = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        x = (x + np.uint64(0x9E3779B97F4A7C15)) & _MASK
        x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _MASK
        x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _MASK
        return x ^ (x >> np.uint64(31))


def hash_normal(keys: np.ndarray, counters: np.ndarray, n: int) -> np.ndarray:
    """(B, n) standard normals, each row a function of its own (key, counter) only."""
    with np.errstate(over="ignore"):
        base = _splitmix(keys.astype(np.uint64) ^ _splitmix(counters.astype(np.uint64)))
        j = np.arange(2 * n, dtype=np.uint64)
        bits = _splitmix(base[:, None] + j[None] * np.uint64(0xD1B54A32D192ED03))
    u = ((bits >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)
    u1, u2 = u[:, :n], u[:, n:]
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


class ScriptedExpert:
    """Waypoint controller with noise for ``TabletopEnv`` (see the module docstring)."""

    def __init__(self, noise: float = 0.3, seed: int = 0, waypoint_noise: float | None = None) -> None:
        if noise < 0:
            raise ConfigError(f"expert noise must be >= 0, got {noise}")
        self.noise = float(noise)
        """Std of the per-step velocity noise (action units)."""
        self.waypoint_noise = 0.04 * self.noise if waypoint_noise is None else float(waypoint_noise)
        """Std of the per-episode waypoint offset (world units)."""
        self.seed = int(seed)
        self._keys: dict[object, int] = {}

    def _key(self, spec: object) -> int:
        if spec not in self._keys:
            self._keys[spec] = zlib.crc32(repr((self.seed, spec)).encode()) | (
                zlib.crc32(repr(spec).encode()) << 32
            )
        return self._keys[spec]

    def act(self, env: TabletopEnv, instructions: Sequence[str] | None = None) -> np.ndarray:
        """Actions (B, 3) float32 for every slot of ``env``; ``instructions`` None follows each slot's task."""
        wd = env.world
        B = wd.B
        if instructions is None:
            kind, obj, ref = wd.goal_kind, wd.goal_obj, wd.goal_ref
        else:
            if len(instructions) != B:
                raise ConfigError(f"got {len(instructions)} instructions for {B} slots")
            kind = np.zeros((B, w.MAX_GOALS), np.int64)
            obj = np.zeros_like(kind)
            ref = np.zeros_like(kind)
            for i, text in enumerate(instructions):
                layout = env.layouts[i]
                if layout is None:
                    continue
                for g, (k, o, r) in enumerate(parse(text, layout.names)):
                    kind[i, g], obj[i, g], ref[i, g] = k, o, r
        keys = np.array([self._key(s) for s in env.specs], dtype=np.uint64)
        return self._control(wd, kind, obj, ref, keys, env.t)

    def _control(self, wd: w.World, kind, obj, ref, keys: np.ndarray, t: np.ndarray) -> np.ndarray:
        B = wd.B
        rows = np.arange(B)
        saved = wd.goal_kind, wd.goal_obj, wd.goal_ref
        wd.goal_kind, wd.goal_obj, wd.goal_ref = kind, obj, ref
        try:
            met = wd.goal_met()
        finally:
            wd.goal_kind, wd.goal_obj, wd.goal_ref = saved
        pending = (kind != w.GOAL_NONE) & ~met
        finished = ~pending.any(1)
        gi = pending.argmax(1)
        k = kind[rows, gi]
        o = obj[rows, gi]
        r = ref[rows, gi]
        g = wd.gripper
        held = wd.held
        o_pos = wd.pos[rows, o]
        r_pos = wd.pos[rows, r]
        # Per-episode, per-goal waypoint error (counter: goal index, far from the step counters).
        offset = hash_normal(keys, np.uint64(1 << 40) + gi.astype(np.uint64), 4) * self.waypoint_noise
        grasp_off, drop_off = offset[:, :2], offset[:, 2:]

        target = g.copy()
        close = np.zeros(B, bool)

        moves = (k == w.GOAL_PICK) | (k == w.GOAL_PLACE) | (k == w.GOAL_RIGHT_OF)
        fixture = (k == w.GOAL_CLOSE) | (k == w.GOAL_OPEN)
        has_obj = held == o
        busy = ((held >= 0) & ~has_obj) | ((wd.handle >= 0) & (wd.handle != o))

        # Carrying the goal's object: go to the drop point (held object over it), then open.
        r_obj = cat.RADIUS[wd.category[rows, o]]
        r_ref = cat.RADIUS[wd.category[rows, r]]
        drop = np.where(
            (k == w.GOAL_RIGHT_OF)[:, None],
            r_pos + np.stack([r_ref + r_obj + RIGHT_OF_GAP, np.zeros(B)], 1),
            r_pos,
        )
        drop = drop + drop_off
        carry_target = drop - (o_pos - g)
        at_drop = np.linalg.norm(carry_target - g, axis=1) < DROP_TOL
        carrying = moves & has_obj
        target = np.where(carrying[:, None], carry_target, target)
        close = np.where(carrying, (k == w.GOAL_PICK) | (~at_drop & wd.closing), close)
        target = np.where((carrying & (k == w.GOAL_PICK))[:, None], g, target)

        # On the goal's handle: drive it towards its closed (or open) position, let go when there.
        f_open = wd.openness[rows, o]
        sign = np.where(k == w.GOAL_OPEN, 1.0, -1.0)
        on_handle = fixture & (wd.handle == o)
        next_open = np.clip(f_open + sign * 0.2, 0.0, 1.0)
        probe = _handle_at(wd, o, next_open)
        target = np.where(on_handle[:, None], probe, target)
        close = np.where(on_handle, True, close)

        # Free hand: go to the grasp point (object or handle), stop and close when there. While
        # closing, a wider radius keeps noise from aborting the grasp; after a miss, reopen and retry.
        free = ~busy & ~carrying & ~on_handle & ~finished
        grasp_point = np.where(fixture[:, None], wd.handle_pos()[rows, o], o_pos) + grasp_off
        dist = np.linalg.norm(grasp_point - g, axis=1)
        missed = wd.closing & (wd.opening <= 1e-6)
        keep_closing = wd.closing & ~missed & (dist < 3 * GRASP_TOL)
        start_closing = ~wd.closing & (wd.opening >= 1.0 - 1e-9) & (dist < GRASP_TOL)
        close_free = keep_closing | start_closing
        target = np.where(free[:, None], np.where(close_free[:, None], g, grasp_point), target)
        close = np.where(free, close_free, close)

        # Holding something else: let it go where it is. Finished: stay, keep a picked object.
        close = np.where(busy & ~finished, False, close)
        target = np.where((busy | finished)[:, None], g, target)
        close = np.where(finished, held >= 0, close)

        v = (target - g) / w.MAX_SPEED
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        v = v / np.maximum(norm, 1.0)
        v = v + hash_normal(keys, t.astype(np.uint64), 2) * self.noise
        grip = np.where(close, 1.0, -1.0)
        return np.clip(np.concatenate([v, grip[:, None]], 1), -1.0, 1.0).astype(np.float32)


def _handle_at(wd: w.World, slot: np.ndarray, openness: np.ndarray) -> np.ndarray:
    """(B, 2) where slot ``slot[b]``'s handle would be at ``openness[b]``."""
    rows = np.arange(wd.B)
    kind = cat.FIXTURE[wd.category[rows, slot]]
    base = wd.base[rows, slot]
    drawer = base + np.stack([np.zeros(wd.B), -cat.DRAWER_TRAVEL * openness + cat.DRAWER_HANDLE_OFFSET], 1)
    angle = -openness * cat.MICROWAVE_DOOR_OPEN_ANGLE
    arm = 0.92 * cat.MICROWAVE_DOOR_LENGTH
    micro = base + np.array(cat.MICROWAVE_HINGE) + arm * np.stack([np.cos(angle), np.sin(angle)], 1)
    return np.where((kind == cat.FIXTURE_DRAWER)[:, None], drawer, micro)
