"""The environment seam: B episodes stepped as one batch, observations rendered on demand.

An environment is vectorised: ``step`` takes actions for all B slots at once. Rendering is the
expensive part, so ``step`` returns only flags and ``observe`` renders when the rollout engine
needs an observation (at replan steps). Slots are reset independently so that the rollout engine
can refill a batch as episodes finish.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol
from typing import runtime_checkable

import numpy as np

# A batched observation: name -> array with a leading batch axis, e.g.
#   "agent_image": (B, S, S, 3) uint8, "wrist_image": (B, S, S, 3) uint8, "state": (B, D) float32
Observation = dict[str, np.ndarray]


@dataclass(frozen=True)
class EpisodeSpec:
    """What one episode is: which task, in which visual condition, from which seed, told what."""

    task: str
    """Task name (its success predicate and nominal instruction come from the task)."""
    condition: str = "nominal"
    """Visual condition: scene, viewpoint, distractors, lighting."""
    seed: int = 0
    """Seeds the initial state (object placement) and any per-episode noise."""
    perturbation: str = "nominal"
    """Semantic perturbation of the instruction: "nominal" or a paraphrase id such as "sood1"."""


@dataclass(frozen=True)
class EnvInfo:
    """What a slot is running now; the rollout engine reads limits from here, never from constants."""

    spec: EpisodeSpec
    instruction: str
    """The instruction the VLA is told under this spec's semantic perturbation."""
    max_steps: int
    """Control steps before the episode is cut off (wait steps not included)."""
    wait_steps: int = 0
    """Steps of ``wait_action`` at the start while objects settle (LIBERO: 10)."""


@dataclass(frozen=True)
class StepResult:
    done: np.ndarray
    """(B,) bool: the episode in this slot has ended (success or failure)."""
    success: np.ndarray
    """(B,) bool: the task's success predicate holds."""


@runtime_checkable
class VecEnv(Protocol):
    """B environment slots stepped together."""

    @property
    def num_envs(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    def reset(self, specs: Sequence[EpisodeSpec], env_ids: Sequence[int] | None = None) -> None:
        """Start ``specs[i]`` in slot ``env_ids[i]`` (all slots when ``env_ids`` is None)."""
        ...

    def step(self, actions: np.ndarray) -> StepResult:
        """Apply ``actions`` (B, A) to every slot; finished slots ignore theirs until reset."""
        ...

    def observe(self, env_ids: Sequence[int] | None = None) -> Observation:
        """Render the observation of the given slots (all when None)."""
        ...

    def info(self, env_id: int) -> EnvInfo: ...


@runtime_checkable
class SubtaskOracle(Protocol):
    """Environments that know, from simulator state, which subtask is under way (oracle narrator)."""

    def current_subtask(self, env_ids: Sequence[int] | None = None) -> list[str]:
        """The instruction of the subtask each slot should be doing now."""
        ...
