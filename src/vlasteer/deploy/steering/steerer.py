"""``Steerer``: the prompt-rewriting half of the steered VLA, for callers that see requests, not environments.

Rows are episode "slots" (the steering proxy uses one per connection); episodes start explicitly or
when a slot's prompt changes, and the gate runs at each episode's first request.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from collections.abc import Sequence

from vlasteer.deploy.steering.config import SteerConfig
from vlasteer.deploy.steering.record import SteerRecord
from vlasteer.deploy.steering.source import steered_source
from vlasteer.environment import EnvInfo
from vlasteer.environment import EpisodeSpec
from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.rollouts.language_sources import Gate
from vlasteer.rollouts.language_sources import LanguagePolicyLike

_FOREVER = 10**9  # a Steerer's episodes end when told, not after a step count


class Steerer:
    """Rewrites prompts request by request: rows are slots (episodes), the gate runs at each episode's o_0.

    ``rewrite(observations, prompts, slots=None, episode_start=None)`` returns the prompts to send the VLA.
    ``prompts`` are the task instructions the client sends. A slot starts a new episode when
    ``episode_start`` says so, when it has none, or (``new_episode_on_prompt_change``) when its prompt
    differs from the running episode's instruction. Every decision, ψ and ℓ_t lands in
    ``source.records`` and is handed to ``on_record`` when the episode ends.
    """

    def __init__(
        self,
        lfp: LanguagePolicyLike,
        gate: Gate,
        config: SteerConfig | None = None,
        *,
        on_record: Callable[[SteerRecord], None] | None = None,
    ) -> None:
        self.config = config or SteerConfig(variant="NR")
        self.source = steered_source(self.config, lfp, gate, on_record=on_record)
        self._step: dict[int, int] = {}
        self._lock = threading.Lock()

    def start_episode(self, slot: int, instruction: str) -> SteerRecord:
        """Begin a new episode in ``slot`` with task ``instruction`` (the gate runs at its next request)."""
        if not isinstance(instruction, str):
            raise ConfigError(f"instruction must be a string, got {type(instruction).__name__}")
        spec = EpisodeSpec(task=instruction)
        self.source.reset(slot, spec, EnvInfo(spec=spec, instruction=instruction, max_steps=_FOREVER))
        self._step[slot] = 0
        rec = self.source.record(slot)
        assert rec is not None
        return rec

    def end_episode(self, slot: int) -> None:
        self.source.end(slot)
        self._step.pop(slot, None)

    def rewrite(
        self,
        observations: Observation,
        prompts: Sequence[str],
        slots: Sequence[int] | None = None,
        episode_start: Sequence[bool] | None = None,
    ) -> list[str]:
        """The prompts to give the VLA for B rows of ``observations`` (B, ...) and their task ``prompts``."""
        prompts = list(prompts)
        slots = list(range(len(prompts))) if slots is None else [int(s) for s in slots]
        if len(slots) != len(prompts):
            raise ConfigError(f"got {len(slots)} slots for {len(prompts)} prompts; pass one slot per row")
        starts = [False] * len(prompts) if episode_start is None else [bool(s) for s in episode_start]
        with self._lock:  # one request at a time per Steerer: episode state is per slot, not per thread
            for slot, prompt, start in zip(slots, prompts, starts, strict=True):
                rec = self.source.record(slot)
                changed = (
                    rec is not None and self.config.new_episode_on_prompt_change and rec.instruction != prompt
                )
                if start or rec is None or changed:
                    self.start_episode(slot, prompt)
            steps = [self._step[s] for s in slots]
            out = self.source.prompts(None, slots, observations, steps)
            for s in slots:
                self._step[s] += 1
            return out

    def record(self, slot: int) -> SteerRecord | None:
        return self.source.record(slot)

    def close(self) -> None:
        self.source.close()
