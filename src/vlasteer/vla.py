"""The VLA seam: a frozen policy mapping observations and prompts to action chunks.

``infer`` is batched over B environments. The rollout engine executes the first ``replan_steps``
actions of each chunk and asks again (receding horizon). H, A and h come from the metadata: a
backend reads them from its checkpoint or its server, never from constants in the caller.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.environment import Observation


class VLAError(RuntimeError):
    """An infrastructure fault while asking the VLA (server down, timeout, malformed reply, NaN).

    Never a task failure: the rollout engine records it as an error with its cause.
    """


@dataclass(frozen=True)
class VLAMetadata:
    action_horizon: int
    """H: actions in one chunk."""
    action_dim: int
    """A: dimensions of one action."""
    replan_steps: int
    """h <= H: actions executed before the VLA is asked again."""

    def __post_init__(self) -> None:
        if not 1 <= self.replan_steps <= self.action_horizon:
            raise ValueError(
                f"replan_steps (h={self.replan_steps}) must be between 1 and action_horizon (H={self.action_horizon})"
            )
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be positive, got {self.action_dim}")


@runtime_checkable
class VLA(Protocol):
    @property
    def metadata(self) -> VLAMetadata: ...

    def infer(
        self,
        observations: Observation,
        prompts: Sequence[str],
        noise_seeds: np.ndarray | None = None,
    ) -> np.ndarray:
        """Sample action chunks (B, H, A) for B observations and their prompts.

        ``noise_seeds`` (B,) int64, when given, makes each row's sample a function of its own seed
        only, so results do not depend on how episodes were batched. Backends that cannot honour
        it (a remote server) ignore it.
        """
        ...
