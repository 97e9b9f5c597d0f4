"""The configuration of a best-arm search and the values it hands its caller.

``BestArmConfig`` (how interactive search spends rollouts), the base arm's id ``BASE``, the method
names, and the protocol's value types ``Pull`` (rollouts owed) and ``ArmEstimate`` (one arm's tally).
The search state machine and its three methods live in ``best_arm.py``; the KL confidence bounds
the adaptive methods use live in ``best_arm_bounds.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from vlasteer.errors import ConfigError
from vlasteer.errors import check_name

BASE = "__base__"
"""The arm id of base rollouts (the VLA with the plain task instruction)."""

METHODS = ("successive_halving", "lucb", "elimination")


@dataclass(frozen=True)
class BestArmConfig:
    """How interactive search spends rollouts on the candidates of one (task, context)."""

    method: Literal["successive_halving", "lucb", "elimination"] = "successive_halving"
    """"successive_halving" (the paper), or an adaptive method: "lucb" or "elimination"."""
    initial_rollouts: int = 25
    """Successive halving: rollouts for every candidate in the first round (the paper's M = 25)."""
    keep_top: int = 8
    """Successive halving: candidates kept after the first round (the paper's G = 8)."""
    extra_rollouts: int = 75
    """Successive halving: further rollouts for each kept candidate (the paper's 75)."""
    base_rollouts: int = 100
    """Rollouts of the base VLA with the task instruction, for Δ̂ (shared by all candidates)."""
    delta: float = 0.1
    """Adaptive: confidence level of the KL bounds (smaller: wider bounds, later stopping)."""
    epsilon: float = 0.05
    """Adaptive: stop once the leader is provably within epsilon (success rate) of the best."""
    warmup_rollouts: int = 10
    """Adaptive: rollouts for every candidate before the confidence bounds steer allocation."""
    batch_rollouts: int = 5
    """Adaptive: rollouts per pulled candidate per round (executors run rollouts in batches)."""
    challengers: int = 1
    """LUCB: challengers pulled beside the leader each round (1 is classic LUCB; more means fewer rounds)."""
    budget: int | None = None
    """Adaptive: cap on candidate rollouts; None caps at half of what successive halving would spend."""
    seed: int = 0
    """Seeds the tie-break order between candidates with equal means."""

    def __post_init__(self) -> None:
        check_name("best-arm method", self.method, METHODS)
        positive = ("initial_rollouts", "keep_top", "warmup_rollouts", "batch_rollouts", "challengers")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}.")
        for name in ("extra_rollouts", "base_rollouts"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if not 0.0 < self.delta < 1.0:
            raise ConfigError(f"delta must be strictly between 0 and 1 (e.g. 0.1), got {self.delta}.")
        if not 0.0 <= self.epsilon < 1.0:
            raise ConfigError(
                f"epsilon must be in [0, 1) (a success-rate gap, e.g. 0.05), got {self.epsilon}."
            )
        if self.budget is not None and self.budget < 1:
            raise ConfigError(f"budget must be a positive number of rollouts or None, got {self.budget}.")

    def sh_budget(self, n_candidates: int) -> int:
        """Candidate rollouts successive halving spends on ``n_candidates`` (base rollouts excluded)."""
        return n_candidates * self.initial_rollouts + min(n_candidates, self.keep_top) * self.extra_rollouts


@dataclass(frozen=True)
class Pull:
    """Run ``count`` rollouts of ``arm``: its rollouts number ``first`` … ``first + count - 1``."""

    arm: str
    first: int
    count: int


@dataclass(frozen=True)
class ArmEstimate:
    """One arm's tally; Δ̂ and its standard error are against the base arm."""

    arm: str
    pulls: int
    successes: int
    mean: float
    se: float
    delta_hat: float
    delta_se: float
    alive: bool


__all__ = [
    "BASE",
    "METHODS",
    "ArmEstimate",
    "BestArmConfig",
    "Pull",
]
