"""``TabletopEnv``: the built-in benchmark behind the ``vlasteer.environment.VecEnv`` seam.

B slots, each running its own episode (task, condition, seed, perturbation). ``step`` is the world's
physics for all slots at once and returns only flags; ``observe`` renders on demand. The env also
implements ``SubtaskOracle``: from simulator state it knows which subtask each slot is on.

Observation (all arrays batch-first):
    agent_image (B, S, S, 3) uint8  top-down camera; pose, background and light from the condition
    wrist_image (B, S, S, 3) uint8  zoomed camera that follows the gripper
    state       (B, 6) float32      proprioception: gripper x, y (world units, table is [-1, 1]),
                                    opening (0 closed .. 1 open; stops at the held object's width),
                                    last grip command (1 close, 0 open), last commanded vx, vy
Action (B, 3) float32 in [-1, 1]: [vx, vy, grip]; velocity times MAX_SPEED per 20 Hz step, grip > 0 closes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vlasteer.environment import EnvInfo
from vlasteer.environment import EpisodeSpec
from vlasteer.environment import Observation
from vlasteer.environment import StepResult
from vlasteer.envs.tabletop import render
from vlasteer.envs.tabletop import world as w
from vlasteer.envs.tabletop.conditions import TEXTURES
from vlasteer.envs.tabletop.conditions import get_condition
from vlasteer.envs.tabletop.layouts import Layout
from vlasteer.envs.tabletop.layouts import make_layout
from vlasteer.envs.tabletop.task_types import Task
from vlasteer.envs.tabletop.tasks import PERTURBATIONS
from vlasteer.envs.tabletop.tasks import get_task
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

ACTION_DIM = 3
STATE_DIM = 6
CONTROL_HZ = 20
ACTION_TOLERANCE = 1e-6


class InvalidActionError(VlasteerError, ValueError):
    """Actions of the wrong shape, non-finite, or out of [-1, 1]."""


@dataclass(frozen=True)
class TabletopConfig:
    image_size: int = 64
    """Side of both camera images, pixels."""
    wrist_zoom: float = 3.0
    """Wrist camera magnification relative to the agent camera at zoom 1."""
    max_objects: int = 8
    """Object slots per table (scene objects plus distractors)."""
    max_steps_scale: float = 1.0
    """Multiplies every task's max_steps (e.g. 1.5 to give a weak policy more time)."""

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 512:
            raise ConfigError(f"image_size must be in [16, 512], got {self.image_size}")
        if not 1.0 <= self.wrist_zoom <= 10.0:
            raise ConfigError(f"wrist_zoom must be in [1, 10], got {self.wrist_zoom}")
        if self.max_objects < 7:
            raise ConfigError(f"max_objects must be >= 7 (scene plus 3 distractors), got {self.max_objects}")
        if self.max_steps_scale <= 0:
            raise ConfigError(f"max_steps_scale must be positive, got {self.max_steps_scale}")


class TabletopEnv:
    """B tabletop episodes stepped together (implements ``VecEnv`` and ``SubtaskOracle``)."""

    def __init__(self, num_envs: int, config: TabletopConfig | None = None) -> None:
        if num_envs < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config or TabletopConfig()
        B = num_envs
        self._B = B
        self.world = w.World(B, self.config.max_objects)
        self.t = np.zeros(B, np.int64)
        self.max_steps = np.ones(B, np.int64)
        self.done = np.ones(B, bool)
        """Slots start done: nothing runs until ``reset``."""
        self.specs: list[EpisodeSpec | None] = [None] * B
        self.tasks: list[Task | None] = [None] * B
        self.layouts: list[Layout | None] = [None] * B
        self._subtask_offset = np.zeros((B, w.MAX_GOALS), np.int64)
        self.cam_center = np.zeros((B, 2))
        self.cam_rotation = np.zeros(B)
        self.cam_half = np.full(B, render.VIEW_HALF_EXTENT)
        self.background = np.zeros((B, 3))
        self.texture = np.zeros(B, np.int64)
        self.texture_scale = np.full(B, 0.25)
        self.texture_contrast = np.zeros(B)
        self.light = np.ones((B, 3))
        S = self.config.image_size
        self._agent_bg = np.zeros((B, S, S, 3), np.uint8)
        """The agent camera is static within an episode: its background is drawn once, at reset."""

    # ------------------------------------------------------------------ VecEnv
    @property
    def num_envs(self) -> int:
        return self._B

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    @property
    def state_dim(self) -> int:
        return STATE_DIM

    @property
    def action_bounds(self) -> tuple[float, float]:
        """Every action entry lies in [low, high]; the rollout engine clips VLA outputs into it."""
        return (-1.0, 1.0)

    def reset(self, specs: Sequence[EpisodeSpec], env_ids: Sequence[int] | None = None) -> None:
        """Start ``specs[i]`` in slot ``env_ids[i]`` (all slots, in order, when ``env_ids`` is None)."""
        specs = list(specs)
        ids = list(range(self._B)) if env_ids is None else [int(i) for i in env_ids]
        if len(specs) != len(ids):
            raise VlasteerError(f"reset got {len(specs)} specs for {len(ids)} slots; pass one spec per slot")
        if len(set(ids)) != len(ids) or any(not 0 <= i < self._B for i in ids):
            raise VlasteerError(f"env_ids must be distinct slots in [0, {self._B}), got {ids}")
        # Validate every spec before touching any slot, so a bad name leaves the env as it was.
        plans = []
        for spec in specs:
            task = get_task(spec.task)
            condition = get_condition(spec.condition)
            check_name("perturbation", spec.perturbation, PERTURBATIONS)
            plans.append((task, condition, make_layout(task, condition, int(spec.seed))))
        for i, spec, (task, condition, layout) in zip(ids, specs, plans, strict=True):
            self.world.load(i, layout.slots, layout.gripper, layout.goals)
            self.specs[i], self.tasks[i], self.layouts[i] = spec, task, layout
            self.t[i] = 0
            self.max_steps[i] = max(1, round(task.max_steps * self.config.max_steps_scale))
            self.done[i] = False
            offsets, o = [], 0
            for g in task.goals:
                offsets.append(o)
                o += 2 if g.kind in (w.GOAL_PLACE, w.GOAL_RIGHT_OF) else 1
            self._subtask_offset[i] = 0
            self._subtask_offset[i, : len(offsets)] = offsets
            self.cam_center[i] = layout.camera_center
            self.cam_rotation[i] = layout.camera_rotation
            self.cam_half[i] = render.VIEW_HALF_EXTENT / layout.camera_zoom
            self.background[i] = condition.background
            self.texture[i] = TEXTURES.index(condition.texture)
            self.texture_scale[i] = condition.texture_scale
            self.texture_contrast[i] = condition.texture_contrast
            self.light[i] = condition.brightness * np.array(condition.tint)
        sel = np.array(ids, dtype=np.int64)
        if sel.size:
            self._agent_bg[sel] = render.background(
                self._agent_camera(sel), self._look(sel), self.config.image_size
            )

    def step(self, actions: np.ndarray) -> StepResult:
        """Apply ``actions`` (B, 3) in [-1, 1]; finished slots ignore theirs until reset."""
        actions = self._check_actions(actions)
        live = ~self.done
        self.world.step(np.clip(actions, -1.0, 1.0), live)
        self.t = self.t + live
        success = self.world.success()
        self.done = self.done | (live & (success | (self.t >= self.max_steps)))
        return StepResult(done=self.done.copy(), success=success)

    def observe(self, env_ids: Sequence[int] | None = None) -> Observation:
        ids = self._ids(env_ids)
        size = self.config.image_size
        wrist_half = np.full(len(ids), render.VIEW_HALF_EXTENT / self.config.wrist_zoom)
        wrist = render.Camera(self.world.gripper[ids] + np.array([0.0, 0.06]), np.zeros(len(ids)), wrist_half)
        look = self._look(ids)
        return {
            "agent_image": render.draw_world(
                self.world, ids, self._agent_camera(ids), look, size, self._agent_bg[ids]
            ),
            "wrist_image": render.draw_world(self.world, ids, wrist, look, size),
            "state": self.world.proprio()[ids],
        }

    def info(self, env_id: int) -> EnvInfo:
        spec = self.specs[env_id]
        if spec is None:
            raise VlasteerError(f"slot {env_id} has not been reset yet; call reset first")
        task = self.tasks[env_id]
        return EnvInfo(
            spec=spec,
            instruction=task.instruction_for(spec.perturbation),
            max_steps=int(self.max_steps[env_id]),
            wait_steps=0,
        )

    # ------------------------------------------------------------------ SubtaskOracle
    def current_subtask(self, env_ids: Sequence[int] | None = None) -> list[str]:
        """The subtask instruction each slot should be doing now, read from the simulator state."""
        ids = self._ids(env_ids)
        goal, holding = self._progress()
        out = []
        for i in ids:
            task = self.tasks[i]
            if task is None:
                raise VlasteerError(f"slot {i} has not been reset yet; call reset first")
            out.append(task.subtasks[self._subtask_offset[i, goal[i]] + holding[i]])
        return out

    def subtask_index(self) -> np.ndarray:
        """(B,) index into each slot's ``task.subtasks`` of the subtask under way."""
        goal, holding = self._progress()
        return np.take_along_axis(self._subtask_offset, goal[:, None], 1)[:, 0] + holding

    def _progress(self) -> tuple[np.ndarray, np.ndarray]:
        """First unmet goal (the last goal once all hold) and whether its object is in the gripper."""
        wd = self.world
        met = wd.goal_met()
        real = wd.goal_kind != w.GOAL_NONE
        pending = real & ~met
        n_goals = real.sum(1)
        goal = np.where(pending.any(1), pending.argmax(1), np.maximum(n_goals - 1, 0))
        kind = np.take_along_axis(wd.goal_kind, goal[:, None], 1)[:, 0]
        obj = np.take_along_axis(wd.goal_obj, goal[:, None], 1)[:, 0]
        moves = (kind == w.GOAL_PLACE) | (kind == w.GOAL_RIGHT_OF)
        all_met = ~pending.any(1)
        holding = (moves & ((wd.held == obj) | all_met)).astype(np.int64)
        return goal, holding

    # ------------------------------------------------------------------ helpers
    def _agent_camera(self, ids: np.ndarray) -> render.Camera:
        return render.Camera(self.cam_center[ids], self.cam_rotation[ids], self.cam_half[ids])

    def _look(self, ids: np.ndarray) -> render.Look:
        return render.Look(
            self.background[ids],
            self.texture[ids],
            self.texture_scale[ids],
            self.texture_contrast[ids],
            self.light[ids],
        )

    def success(self) -> np.ndarray:
        """(B,) the task's success predicate, now."""
        return self.world.success()

    def _ids(self, env_ids: Sequence[int] | None) -> np.ndarray:
        if env_ids is None:
            return np.arange(self._B)
        ids = np.asarray(env_ids, dtype=np.int64).reshape(-1)
        if ids.size and (ids.min() < 0 or ids.max() >= self._B):
            raise VlasteerError(f"env_ids must be in [0, {self._B}), got {ids.tolist()}")
        return ids

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions)
        if a.shape != (self._B, ACTION_DIM):
            raise InvalidActionError(
                f"actions must have shape (num_envs, 3) = ({self._B}, 3) as [vx, vy, grip], got {a.shape}"
            )
        if not np.issubdtype(a.dtype, np.number):
            raise InvalidActionError(f"actions must be numeric, got dtype {a.dtype}")
        a = a.astype(np.float64)
        bad = ~np.isfinite(a)
        if bad.any():
            rows = sorted(set(np.nonzero(bad)[0].tolist()))
            raise InvalidActionError(
                f"actions contain NaN or inf in slots {rows}; clip or drop them before stepping"
            )
        over = np.abs(a) > 1.0 + ACTION_TOLERANCE
        if over.any():
            rows = sorted(set(np.nonzero(over)[0].tolist()))
            raise InvalidActionError(
                f"actions must lie in [-1, 1]; slots {rows} have |a| up to {np.abs(a).max():.4g}. Clip them first."
            )
        return a
