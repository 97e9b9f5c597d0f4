"""``SteerConfig``: how the steered VLA decides (NR, RFT, CP), when it talks (sync, async) and its budget."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from vlasteer.errors import ConfigError
from vlasteer.errors import check_name

VARIANTS = ("NR", "RFT", "CP")
MODES = ("sync", "async")
ASYNC_FIRST = ("instruction", "wait")


@dataclass(frozen=True)
class SteerConfig:
    """How the steered VLA decides and when it talks."""

    variant: Literal["NR", "RFT", "CP"] = "CP"
    """NR never refuses; RFT steers iff ψ ≥ 0; CP steers iff ψ ≥ q̂ from ``threshold``."""
    threshold: Path | None = None
    """The calibration JSON written by ``vlasteer calibrate`` (CP only)."""
    mode: Literal["sync", "async"] = "sync"
    """sync: each replan step waits for ℓ_t (the paper); async: the LFP runs beside the loop, never waited on."""
    budget_ms: float | None = None
    """Deployment: longest the gate plus the LFP may take per request before the instruction is used instead
    (and, with ``async_first="wait"``, the longest the first step waits). None = no limit."""
    fallback: bool = True
    """Deployment: on a gate or LFP error or timeout use the instruction and log why. False raises
    ``LanguageSourceError`` (the rollout engine then records an infrastructure fault and retries)."""
    async_first: Literal["instruction", "wait"] = "instruction"
    """async: what an episode's steps use before its first ℓ arrives (the instruction, or wait once for it)."""
    new_episode_on_prompt_change: bool = True
    """Steerer/proxy: a slot whose incoming prompt differs from its episode's instruction starts a new episode."""
    log_episodes: int = 1000
    """Finished episode records kept in memory (the newest ones)."""

    def __post_init__(self) -> None:
        check_name("steering variant", self.variant, VARIANTS)
        check_name("steering mode", self.mode, MODES)
        check_name("async_first option", self.async_first, ASYNC_FIRST)
        if self.variant == "CP" and self.threshold is None:
            raise ConfigError(
                "variant CP needs threshold: the JSON written by `vlasteer calibrate` (--threshold PATH); "
                "or choose variant NR or RFT"
            )
        if self.variant != "CP" and self.threshold is not None:
            raise ConfigError(
                f"threshold is only read by variant CP, but variant is {self.variant}; drop --threshold or use CP"
            )
        if self.budget_ms is not None and not self.budget_ms > 0:
            raise ConfigError(
                f"budget_ms must be positive milliseconds (or None for no limit), got {self.budget_ms}"
            )
        if self.log_episodes < 1:
            raise ConfigError(f"log_episodes must be at least 1, got {self.log_episodes}")
