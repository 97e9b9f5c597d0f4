"""Fakes that behave like the real seams, for tests and benchmarks of code built on top of them.

``PointReachEnv`` is a tiny numpy ``VecEnv`` (and ``SubtaskOracle``): a point on a square table must
reach a goal region whose side the task names; multi-step tasks visit two regions in order. It has
per-slot reset, deterministic seeded initial states, a success predicate, per-task ``max_steps``,
optional wait steps, and renders a small image only in ``observe``. ``PromptedPointVLA`` is a fake VLA
whose action chunks head towards the directions its prompt names, plus Gaussian noise drawn from each
row's own ``noise_seeds`` entry, so a row's sample never depends on its batch. Both can inject the
infrastructure faults the rollout engine must survive (VLA errors, NaN actions, simulator crashes).

The fake VLA reads direction words from its prompt: it is a test double for the VLA seam, not a
learned model, and nothing outside tests and benchmarks should use it.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlasteer.environment import EnvInfo
from vlasteer.environment import EpisodeSpec
from vlasteer.environment import Observation
from vlasteer.environment import StepResult
from vlasteer.errors import check_name
from vlasteer.vla import VLAError
from vlasteer.vla import VLAMetadata

# Goal regions as unit directions; a task visits its regions in order.
_DIRECTIONS = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "up": (0.0, 1.0), "down": (0.0, -1.0)}


@dataclass(frozen=True)
class PointTask:
    name: str
    regions: tuple[str, ...]
    """Directions of the goal regions, visited in this order."""
    instruction: str
    subtasks: tuple[str, ...]
    paraphrases: dict[str, str]
    max_steps: int


POINT_TASKS: dict[str, PointTask] = {
    t.name: t
    for t in (
        PointTask(
            "reach_left",
            ("left",),
            "move to the left",
            ("move to the left",),
            {"sood1": "head left", "sood2": "go towards the west side"},
            40,
        ),
        PointTask(
            "reach_right",
            ("right",),
            "move to the right",
            ("move to the right",),
            {"sood1": "head right", "sood2": "go towards the east side"},
            40,
        ),
        PointTask(
            "up_then_left",
            ("up", "left"),
            "go up, then go left",
            ("move up", "move to the left"),
            {"sood1": "first the top, afterwards the west side", "sood2": "up and then left"},
            60,
        ),
    )
}
POINT_CONDITIONS = ("nominal", "dark")


class PointReachEnv:
    """B slots of the point-reaching task; implements ``VecEnv`` and ``SubtaskOracle``.

    State per slot: position (2,) in [-1, 1]^2 and the index of the next region to visit. An action
    (2,) in [-1, 1] moves the point by ``speed * action``. A region is reached when the point is within
    ``goal_radius`` of ``0.8 * direction``. The observation is ``{"agent_image": (B, S, S, 3) uint8,
    "wrist_image": (B, S, S, 3) uint8, "state": (B, 3) float32}`` with state = (x, y, stage).
    """

    action_bounds = (-1.0, 1.0)

    def __init__(
        self,
        num_envs: int,
        *,
        image_size: int = 8,
        speed: float = 0.08,
        goal_radius: float = 0.2,
        wait_steps: int = 0,
        max_steps: int | None = None,
        crash_seeds: Sequence[int] = (),
        crash_at_step: int = 3,
        crashes_per_seed: int = 1,
    ) -> None:
        """``crash_seeds``: episodes with these seeds make ``step`` raise (a simulator fault) at their
        ``crash_at_step``-th step, ``crashes_per_seed`` times in this env's lifetime, then run cleanly."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self._n = num_envs
        self.image_size = image_size
        self.speed = speed
        self.goal_radius = goal_radius
        self.wait_steps = wait_steps
        self.max_steps_override = max_steps
        self.wait_action = np.zeros(2, np.float32)
        self._crash_left = {int(s): crashes_per_seed for s in crash_seeds}
        self._crash_at = crash_at_step
        self.pos = np.zeros((num_envs, 2), np.float32)
        self.stage = np.zeros(num_envs, np.int64)
        self.steps = np.zeros(num_envs, np.int64)
        self.done = np.ones(num_envs, bool)
        self.success = np.zeros(num_envs, bool)
        # per-slot goal list padded to 2 regions; n_regions says how many count
        self.goals = np.zeros((num_envs, 2, 2), np.float32)
        self.n_regions = np.ones(num_envs, np.int64)
        self._infos: list[EnvInfo | None] = [None] * num_envs
        self.step_calls = 0
        self.observe_calls = 0
        self.observed_rows = 0

    @property
    def num_envs(self) -> int:
        return self._n

    @property
    def action_dim(self) -> int:
        return 2

    def reset(self, specs: Sequence[EpisodeSpec], env_ids: Sequence[int] | None = None) -> None:
        ids = list(range(self._n)) if env_ids is None else [int(i) for i in env_ids]
        if len(ids) != len(specs):
            raise ValueError(f"reset got {len(specs)} specs for {len(ids)} env_ids")
        for i, spec in zip(ids, specs, strict=True):
            task = POINT_TASKS[check_name("task", spec.task, POINT_TASKS)]
            check_name("condition", spec.condition, POINT_CONDITIONS)
            if spec.perturbation == "nominal":
                instruction = task.instruction
            else:
                instruction = task.paraphrases[
                    check_name("perturbation", spec.perturbation, task.paraphrases)
                ]
            rng = np.random.default_rng([spec.seed, 7])
            self.pos[i] = rng.uniform(-0.3, 0.3, size=2)
            for k in range(2):
                region = task.regions[min(k, len(task.regions) - 1)]
                self.goals[i, k] = 0.8 * np.asarray(_DIRECTIONS[region], np.float32)
            self.n_regions[i] = len(task.regions)
            self.stage[i] = 0
            self.steps[i] = 0
            self.done[i] = False
            self.success[i] = False
            max_steps = self.max_steps_override or task.max_steps
            self._infos[i] = EnvInfo(spec, instruction, max_steps, self.wait_steps)

    def step(self, actions: np.ndarray) -> StepResult:
        actions = np.asarray(actions)
        if actions.shape != (self._n, 2):
            raise ValueError(f"actions must have shape ({self._n}, 2), got {actions.shape}")
        if not np.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf")
        if np.abs(actions).max(initial=0.0) > 1 + 1e-6:
            raise ValueError("actions must lie in [-1, 1]")
        self.step_calls += 1
        live = ~self.done
        self.steps[live] += 1
        for i in np.flatnonzero(live):
            seed = self._infos[i].spec.seed
            if self._crash_left.get(seed, 0) > 0 and self.steps[i] == self._crash_at:
                self._crash_left[seed] -= 1
                raise RuntimeError(f"simulated physics blow-up in slot {i} (seed {seed})")
        self.pos[live] = np.clip(self.pos[live] + self.speed * actions[live], -1.0, 1.0)
        goal = self.goals[np.arange(self._n), np.minimum(self.stage, 1)]
        reached = live & (np.linalg.norm(self.pos - goal, axis=1) < self.goal_radius)
        self.stage[reached] += 1
        finished = live & (self.stage >= self.n_regions)
        self.success |= finished
        self.done |= finished
        return StepResult(done=self.done.copy(), success=self.success.copy())

    def observe(self, env_ids: Sequence[int] | None = None) -> Observation:
        ids = np.arange(self._n) if env_ids is None else np.asarray(env_ids, np.int64)
        self.observe_calls += 1
        self.observed_rows += len(ids)
        s = self.image_size
        img = np.zeros((len(ids), s, s, 3), np.uint8)
        for k, i in enumerate(ids):
            bright = 60 if self._infos[i] is not None and self._infos[i].spec.condition == "dark" else 200
            px = np.clip(((self.pos[i] + 1) / 2 * (s - 1)).round().astype(int), 0, s - 1)
            img[k, s - 1 - px[1], px[0]] = bright
            for g in self.goals[i, : self.n_regions[i]]:
                gx = np.clip(((g + 1) / 2 * (s - 1)).round().astype(int), 0, s - 1)
                img[k, s - 1 - gx[1], gx[0], 1] = 255
        state = np.concatenate([self.pos[ids], self.stage[ids, None].astype(np.float32)], axis=1)
        return {"agent_image": img, "wrist_image": img[:, ::-1].copy(), "state": state.astype(np.float32)}

    def info(self, env_id: int) -> EnvInfo:
        info = self._infos[env_id]
        if info is None:
            raise RuntimeError(f"slot {env_id} has not been reset")
        return info

    def current_subtask(self, env_ids: Sequence[int] | None = None) -> list[str]:
        ids = range(self._n) if env_ids is None else env_ids
        out = []
        for i in ids:
            task = POINT_TASKS[self.info(i).spec.task]
            out.append(task.subtasks[min(int(self.stage[i]), len(task.subtasks) - 1)])
        return out


@dataclass(frozen=True)
class PromptedPointVLA:
    """A fake VLA for ``PointReachEnv``: it steers towards the directions its prompt names.

    The chunk is ``gain * direction + noise_std * N(0, 1)``, noise from ``np.random.default_rng(seed)``
    per row. A prompt naming no direction gets a random direction (from the same row generator), so
    uninformative prompts fail more often: the prompt matters, as for the real VLA.
    Faults: ``fail_calls`` (0-based call numbers) raise ``VLAError``; ``nan_calls`` return NaN in row 0.
    ``calls`` records the batch size of every call.
    """

    action_horizon: int = 10
    replan_steps: int = 5
    gain: float = 1.0
    noise_std: float = 2.0
    fail_calls: frozenset[int] = frozenset()
    nan_calls: frozenset[int] = frozenset()
    latency_s: float = 0.0
    """Sleep this long per call, like a remote server (benchmarks and kill tests)."""
    calls: list[int] = dataclasses.field(default_factory=list, compare=False, repr=False)

    @property
    def metadata(self) -> VLAMetadata:
        return VLAMetadata(action_horizon=self.action_horizon, action_dim=2, replan_steps=self.replan_steps)

    def infer(
        self, observations: Observation, prompts: Sequence[str], noise_seeds: np.ndarray | None = None
    ) -> np.ndarray:
        b = len(prompts)
        if observations["state"].shape[0] != b:
            raise ValueError(f"{observations['state'].shape[0]} observations for {b} prompts")
        call = len(self.calls)
        self.calls.append(b)
        if self.latency_s:
            time.sleep(self.latency_s)
        if call in self.fail_calls:
            raise VLAError(f"fake VLA server unavailable (call {call})")
        if noise_seeds is None:
            noise_seeds = np.random.default_rng(call).integers(0, 2**62, size=b)
        out = np.empty((b, self.action_horizon, 2), np.float32)
        for r, (prompt, seed) in enumerate(zip(prompts, noise_seeds, strict=True)):
            rng = np.random.default_rng(int(seed))
            noise = rng.standard_normal((self.action_horizon, 2))
            words = prompt.lower().replace(",", " ").split()
            d = np.zeros(2)
            for w in words:
                if w in _DIRECTIONS:
                    d += _DIRECTIONS[w]
                    if "then" in words:  # the first named region comes first
                        break
            if not d.any():
                d = rng.standard_normal(2)
            d = d / max(np.linalg.norm(d), 1e-6)
            state = observations["state"][r]
            # drive home only from the current position, like a real policy closing the loop
            target = 0.8 * d - state[:2]
            if np.linalg.norm(target) > 1e-6:
                d = target / np.linalg.norm(target)
            out[r] = self.gain * d + self.noise_std * noise
        if call in self.nan_calls:
            out[0] = np.nan
        return out


def point_specs(
    n: int, tasks: Sequence[str] = tuple(POINT_TASKS), condition: str = "nominal", seed0: int = 0
):
    """``n`` specs cycling through ``tasks`` with seeds ``seed0, seed0 + 1, ...``."""
    return [EpisodeSpec(task=tasks[i % len(tasks)], condition=condition, seed=seed0 + i) for i in range(n)]


@dataclass(frozen=True)
class DyingEnvFactory:
    """An env factory that kills its own process (like a simulator segfault) the first ``deaths`` times.

    Deaths are counted with files in ``flag_dir``, so they survive the process; after that it builds a
    ``PointReachEnv(num_envs)``. For testing executors against dying workers.
    """

    flag_dir: str
    num_envs: int
    deaths: int = 1

    def __call__(self) -> PointReachEnv:
        flags = Path(self.flag_dir)
        flags.mkdir(parents=True, exist_ok=True)
        n = len(list(flags.glob("death-*")))
        if n < self.deaths:
            (flags / f"death-{n}").touch()
            os._exit(1)
        return PointReachEnv(self.num_envs)


class EchoLanguagePolicy:
    """A fake LFP: ``generate`` returns ``"<prefix><task> (stage <k>)"``, k read from the observation.

    It depends on the current observation (the stage channel of ``PointReachEnv``'s state), as a
    closed-loop LFP does, and records every call so tests can check when the LFP was queried.
    """

    def __init__(self, prefix: str = "") -> None:
        self.prefix = prefix
        self.calls: list[int] = []

    def generate(self, observations: Observation, tasks: Sequence[str]) -> list[str]:
        self.calls.append(len(tasks))
        # a real LFP reads the observation; the fake keys on the stage channel of the state
        stage = observations["state"][:, 2]
        return [f"{self.prefix}{t} (stage {int(s)})" for t, s in zip(tasks, stage, strict=True)]
