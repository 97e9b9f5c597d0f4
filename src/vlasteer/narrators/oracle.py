"""The oracle narrator: per-frame labels from simulator ground truth, a stand-in for a VLM.

This is not a model. It reads what the simulator knows and follows the paper's two-stage contract
with perfect answers, so that the rest of the pipeline can run (and be tested) without a VLM:

- the decomposition of a task is its registered subtask list (for the built-in tabletop,
  ``TASKS[task].subtasks``), the same for every video of the task, as the paper's most-frequent
  decomposition is;
- the label of a frame is the subtask the simulator says is under way at that frame:
  ``env.current_subtask()``, which the rollout engine records at every replan step
  (``EpisodeResult.subtasks``) and which arrives here as ``NarratorEpisode.oracle_labels``.

A VLM narrator sees only pixels and makes mistakes; narration quality from this oracle is an upper
bound. Use ``narrators.vlm.VLMNarrator`` for the paper's recipe.
"""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence

from vlasteer.errors import VlasteerError
from vlasteer.narrator import Narration
from vlasteer.narrator import NarrationError
from vlasteer.narrator import NarrationFailure
from vlasteer.narrator import NarrationResult
from vlasteer.narrator import NarratorEpisode
from vlasteer.narrator import check_unique_ids


def tabletop_decompositions() -> dict[str, tuple[str, ...]]:
    """task name -> subtask instructions, from the built-in tabletop's task registry."""
    try:
        from vlasteer.envs.tabletop import TASKS
    except ImportError as err:
        raise VlasteerError(
            f"the oracle narrator needs the built-in tabletop's task registry, which failed to import ({err}); "
            "pass decompositions={task: [subtask, ...]} for other environments"
        ) from err
    return {name: tuple(task.subtasks) for name, task in TASKS.items()}


class OracleNarrator:
    """Narrates from ground truth: a fixed decomposition per task and the recorded per-frame subtask."""

    def __init__(self, decompositions: Mapping[str, Sequence[str]] | None = None) -> None:
        """``decompositions``: task -> ordered subtask instructions; None reads the tabletop's registry."""
        self._given = None if decompositions is None else {k: tuple(v) for k, v in decompositions.items()}

    def _decompositions(self) -> dict[str, tuple[str, ...]]:
        if self._given is None:
            self._given = tabletop_decompositions()
        return self._given

    def narrate(self, episodes: Sequence[NarratorEpisode], *, progress: bool = False) -> NarrationResult:
        check_unique_ids(episodes)
        known = self._decompositions()
        result = NarrationResult()
        for episode in episodes:
            try:
                decomposition = known.get(episode.task)
                if not decomposition:
                    raise NarrationError(
                        f"episode {episode.episode_id!r}: no decomposition for task {episode.task!r} "
                        f"(known tasks: {', '.join(sorted(known)) or 'none'})"
                    )
                if episode.oracle_labels is None:
                    raise NarrationError(
                        f"episode {episode.episode_id!r}: no ground-truth subtask labels; roll it out with "
                        "RolloutConfig(record_subtasks=True) on an env that implements SubtaskOracle"
                    )
                result.decompositions.setdefault(episode.task, decomposition)
                result.narrations.append(
                    Narration(
                        episode.episode_id,
                        episode.task,
                        episode.instruction,
                        decomposition,
                        tuple(episode.oracle_labels),
                    )
                )
            except NarrationError as err:
                result.failures.append(
                    NarrationFailure(episode.episode_id, episode.task, "narrate", str(err))
                )
        return result
