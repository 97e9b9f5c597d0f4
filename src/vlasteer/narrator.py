"""The narrator seam: (episode frames, task) -> per-frame language, with a decomposition shared by the task.

The paper narrates in two stages so that every video of a task gets consistent labels: first a task
decomposition (an ordered list of subtask instructions) is fixed per task, then each frame of each
video is labelled with the subtask under way. A narrator therefore works on a batch of episodes at
once (the decomposition is a property of the task, decided across its videos) and returns, for each
episode, the decomposition and one label per frame, where every label is one of the decomposition's
subtasks. The labels become ℓ in the narrated dataset D_nar of (observation, task, ℓ).

One bad episode never sinks the batch: it is reported in ``NarrationResult.failures`` with the
reason, and left out of ``narrations``.

Backends: ``narrators.oracle.OracleNarrator`` (simulator ground truth, a stand-in for a VLM) and
``narrators.vlm.VLMNarrator`` (any VLM behind an OpenAI-compatible chat endpoint).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.errors import VlasteerError


class NarrationError(VlasteerError):
    """One episode could not be narrated; the message names the episode and the cause."""


@dataclass(frozen=True)
class NarratorEpisode:
    """One video to narrate: its frames and what the robot was asked to do."""

    episode_id: str
    """Unique within a batch; failures and narrations are keyed by it."""
    task: str
    """Task name; episodes of the same task share one decomposition."""
    instruction: str
    """The task description τ the robot was given."""
    frames: np.ndarray
    """(T, H, W, 3) uint8 agent-view frames, one per step to label (the rollout engine records replan steps)."""
    oracle_labels: tuple[str, ...] | None = None
    """(T,) simulator ground truth, ``env.current_subtask()`` at each frame, where the env knows it."""

    def __post_init__(self) -> None:
        frames = np.asarray(self.frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
            raise NarrationError(
                f"episode {self.episode_id!r}: frames must be a non-empty (T, H, W, 3) uint8 array, "
                f"got {frames.dtype} {frames.shape}"
            )
        if self.oracle_labels is not None and len(self.oracle_labels) != len(frames):
            raise NarrationError(
                f"episode {self.episode_id!r}: {len(self.oracle_labels)} oracle labels for {len(frames)} frames; "
                "record env.current_subtask() once per recorded frame"
            )

    @property
    def num_frames(self) -> int:
        return len(self.frames)


@dataclass(frozen=True)
class Narration:
    """Per-frame language for one episode."""

    episode_id: str
    task: str
    instruction: str
    decomposition: tuple[str, ...]
    """The task's subtasks, in order; the same tuple for every episode of the task."""
    labels: tuple[str, ...]
    """(T,) the subtask under way at each frame; each is an element of ``decomposition``."""

    def __post_init__(self) -> None:
        allowed = set(self.decomposition)
        stray = sorted({label for label in self.labels if label not in allowed})
        if stray:
            raise NarrationError(
                f"episode {self.episode_id!r}: labels {stray} are not in the task's decomposition {list(self.decomposition)}"
            )

    def label_indices(self) -> np.ndarray:
        """(T,) int: index of each frame's label in ``decomposition``."""
        index = {s: i for i, s in enumerate(self.decomposition)}
        return np.array([index[label] for label in self.labels], dtype=np.int64)


@dataclass(frozen=True)
class NarrationFailure:
    episode_id: str
    task: str
    stage: str
    """Which step failed: "decompose" (the episode cast no vote; it may still be narrated) or "narrate" (skipped)."""
    error: str


@dataclass
class NarrationResult:
    narrations: list[Narration] = field(default_factory=list)
    failures: list[NarrationFailure] = field(default_factory=list)
    decompositions: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """task -> the decomposition every narration of that task uses."""
    votes: dict[str, dict[str, int]] = field(default_factory=dict)
    """task -> {" | ".join(decomposition): videos proposing it}, for the record (VLM narrator)."""

    @property
    def skipped(self) -> list[str]:
        """Episodes with no narration."""
        narrated = {n.episode_id for n in self.narrations}
        return sorted({f.episode_id for f in self.failures if f.episode_id not in narrated})

    def rows(self) -> list[dict[str, object]]:
        """One row per (episode, frame): what D_nar stores next to the frames."""
        return [
            {
                "episode_id": n.episode_id,
                "frame": t,
                "task": n.task,
                "instruction": n.instruction,
                "language": label,
                "subtask_index": int(i),
            }
            for n in self.narrations
            for t, (label, i) in enumerate(zip(n.labels, n.label_indices(), strict=True))
        ]


@runtime_checkable
class Narrator(Protocol):
    def narrate(self, episodes: Sequence[NarratorEpisode], *, progress: bool = False) -> NarrationResult:
        """Narrate a batch; episodes of one task share the decomposition chosen across that task's videos."""
        ...


def check_unique_ids(episodes: Sequence[NarratorEpisode]) -> None:
    counts = Counter(e.episode_id for e in episodes)
    repeated = sorted(k for k, v in counts.items() if v > 1)
    if repeated:
        raise NarrationError(f"episode ids must be unique in a batch; repeated: {repeated[:5]}")


def most_frequent(
    decompositions: Sequence[tuple[str, ...]],
) -> tuple[tuple[str, ...], dict[tuple[str, ...], int]]:
    """The decomposition proposed most often (ties go to the one proposed first), and the vote counts."""
    if not decompositions:
        raise NarrationError("no decomposition to choose from")
    counts = Counter(decompositions)
    first_seen = {d: i for i, d in reversed(list(enumerate(decompositions)))}
    best = max(counts, key=lambda d: (counts[d], -first_seen[d]))
    return best, dict(counts)


def episode_from_rollout(result: object, episode_id: str | None = None) -> NarratorEpisode:
    """A ``NarratorEpisode`` from a rollout engine ``EpisodeResult`` recorded with frames (and subtasks).

    One frame per replan step, so narrations come out one label per replan step.
    """
    frames = getattr(result, "frames", None)
    spec = getattr(result, "spec", None)
    if frames is None or spec is None:
        raise NarrationError(
            "a rollout needs recorded frames to be narrated; run it with RolloutConfig(record_frames=True)"
        )
    if episode_id is None:
        episode_id = f"{spec.task}/{spec.condition}/{spec.perturbation}/{spec.seed}"
    subtasks = getattr(result, "subtasks", None)
    return NarratorEpisode(
        episode_id=episode_id,
        task=spec.task,
        instruction=str(getattr(result, "instruction", "")),
        frames=np.asarray(frames),
        oracle_labels=None if subtasks is None else tuple(subtasks),
    )
