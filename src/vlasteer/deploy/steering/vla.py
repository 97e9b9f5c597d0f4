"""``SteeredVLA``: a ``VLA`` that wraps a ``VLA``, rewriting each request's prompts with a ``Steerer``.

Its rows are slots, so behind ``PolicyServer`` (which batches rows from many connections) serve it to
one client with ``max_batch=1``; robots should go through the steering proxy, which keeps state per
connection.
"""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Sequence

import numpy as np

from vlasteer.deploy.steering.config import SteerConfig
from vlasteer.deploy.steering.record import SteerRecord
from vlasteer.deploy.steering.steerer import Steerer
from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.rollouts.language_sources import Gate
from vlasteer.rollouts.language_sources import LanguagePolicyLike
from vlasteer.vla import VLA
from vlasteer.vla import VLAMetadata


class SteeredVLA:
    """A ``VLA`` that wraps a ``VLA``: ``infer`` rewrites the prompts with a ``Steerer``, then asks ``vla``.

    Use ``start_episode(slot, instruction)`` (or ``infer(..., episode_start=...)``) to mark episodes;
    without it, a row's prompt change starts a new episode (``SteerConfig.new_episode_on_prompt_change``).
    In the rollout engine prefer ``steered_source`` with the plain VLA: the engine knows the episodes.
    """

    def __init__(
        self,
        vla: VLA,
        lfp: LanguagePolicyLike,
        gate: Gate,
        config: SteerConfig | None = None,
        *,
        on_record: Callable[[SteerRecord], None] | None = None,
    ) -> None:
        if not isinstance(vla, VLA):
            raise ConfigError(
                f"{type(vla).__name__} is not a VLA: it needs a `metadata` property and `infer`"
            )
        self.vla = vla
        self.steerer = Steerer(lfp, gate, config, on_record=on_record)
        self.last_prompts: list[str] = []
        """The prompts the wrapped VLA was given in the last ``infer``."""

    @property
    def metadata(self) -> VLAMetadata:
        return self.vla.metadata

    def start_episode(self, slot: int, instruction: str) -> SteerRecord:
        return self.steerer.start_episode(slot, instruction)

    def record(self, slot: int) -> SteerRecord | None:
        return self.steerer.record(slot)

    @property
    def records(self) -> Sequence[SteerRecord]:
        return self.steerer.source.records

    def infer(
        self,
        observations: Observation,
        prompts: Sequence[str],
        noise_seeds: np.ndarray | None = None,
        *,
        slots: Sequence[int] | None = None,
        episode_start: Sequence[bool] | None = None,
    ) -> np.ndarray:
        """Action chunks (B, H, A) from the wrapped VLA, under the steered prompts."""
        self.last_prompts = self.steerer.rewrite(observations, prompts, slots, episode_start)
        return self.vla.infer(observations, self.last_prompts, noise_seeds)

    def close(self) -> None:
        self.steerer.close()
