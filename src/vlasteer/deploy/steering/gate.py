"""The steering gate for a variant: ψ = head(LFP features at o_0, task), then the variant's threshold.

NR, RFT and CP are one ``calibration.ImprovementGate`` with different thresholds (−∞, 0, q̂). NR without
an improvement head is ``always_steer`` (ψ is then not computed and logged as None). The rollout engine's
``Steered``, the deployment's ``SteeredSource`` and the proxy all take the gate built here (or a user's
``gate(observations, tasks) -> [bool]``) and read it through ``language_sources.read_gate``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from vlasteer.calibration import ImprovementGate
from vlasteer.deploy.steering.config import SteerConfig
from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.rollouts.language_sources import Gate
from vlasteer.thresholds import AnyThreshold
from vlasteer.thresholds import Threshold
from vlasteer.thresholds import load_threshold


def threshold_for(config: SteerConfig) -> AnyThreshold:
    """The threshold a variant uses: NR −∞, RFT 0, CP the calibrated q̂ (loaded from ``config.threshold``)."""
    if config.variant == "NR":
        return Threshold.fixed(-math.inf)
    if config.variant == "RFT":
        return Threshold.fixed(0.0)
    return load_threshold(config.threshold)


def always_steer(observations: Observation, tasks: Sequence[str]) -> list[bool]:
    """The NR gate when no improvement head is loaded (ψ is then not computed, and logged as None)."""
    return [True] * len(tasks)


def make_gate(config: SteerConfig, lfp: Any, head: Any | None) -> Gate:
    """ψ = head(lfp.features(o_0, task)) against the variant's threshold; NR without a head always steers."""
    if head is None:
        if config.variant != "NR":
            raise ConfigError(
                f"variant {config.variant} needs an improvement head (--head PATH) to compute ψ; only NR runs without one"
            )
        return always_steer
    if not callable(getattr(lfp, "features", None)):
        raise ConfigError(
            f"the gate needs the LFP's features(observations, tasks); {type(lfp).__name__} has none"
        )
    return ImprovementGate(lfp.features, head, threshold_for(config))
