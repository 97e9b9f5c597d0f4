"""``SteerRecord``: everything the steered VLA decided in one episode (the deployment log's unit)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from vlasteer.environment import EpisodeSpec


@dataclass
class SteerRecord:
    """Everything the steered VLA decided in one episode."""

    slot: int
    """Env slot (rollouts) or connection slot (proxy) the episode ran in."""
    episode: int
    """Running episode number, unique within one ``SteeredSource``."""
    instruction: str
    """The task instruction (what passes through when refusing)."""
    spec: EpisodeSpec | None = None
    steer: bool | None = None
    """The gate's decision at o_0 (None until the first replan step)."""
    psi: float | None = None
    """ψ(o_0, task), when the gate computes it."""
    gate_ms: float | None = None
    prompts: list[str] = dataclasses.field(default_factory=list)
    """ℓ_t actually given to the VLA at every replan step (the instruction when refusing or falling back)."""
    step_ms: list[float] = dataclasses.field(default_factory=list)
    """Per replan step: time spent producing the prompt (gate + LFP, or the async hand-off)."""
    fallbacks: list[tuple[int, str]] = dataclasses.field(default_factory=list)
    """(replan step, why) every time the instruction was used because the gate or LFP failed or was slow."""

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["spec"] = dataclasses.asdict(self.spec) if self.spec is not None else None
        return out
