"""The VLM narrator: the paper's two-stage recipe over any OpenAI-compatible chat endpoint.

1. Decompose: for each video, send ``decompose_frames`` evenly spaced frames and the task description,
   and ask for the ordered list of subtasks (JSON).
2. Vote: per task, keep the most frequent decomposition across its videos (compared after trimming
   whitespace, case and a final full stop), so that every video of a task is labelled against the
   same subtask list.
3. Narrate: for each video, send up to ``narrate_frames`` evenly spaced frames with that decomposition
   and ask for one subtask number per frame (JSON). When the video has more frames than were sent,
   each frame takes the label of the nearest frame that was sent.

A reply that does not parse or does not fit (wrong count, a number out of range) gets
``repair_attempts`` re-asks that quote the problem; then the video fails with an error naming it.
Transport faults (timeouts, a dead server) are retried inside the chat client. Either way one video's
failure is reported in ``NarrationResult.failures`` and the rest of the batch goes on. A video whose
decomposition failed casts no vote but is still narrated against its task's decomposition.

Prompts are the editable templates ``prompts/narrator_decompose.txt`` and
``prompts/narrator_narrate.txt`` (or your own files, via the ``*_prompt`` fields).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from typing import Any

import numpy as np

from vlasteer.chat.chat_config import ChatConfig
from vlasteer.chat.messages import Message
from vlasteer.chat.messages import assistant_message
from vlasteer.chat.messages import extract_json
from vlasteer.chat.messages import system_message
from vlasteer.chat.messages import user_message
from vlasteer.chat.openai_chat import ChatClient
from vlasteer.chat.openai_chat import ChatError
from vlasteer.errors import ConfigError
from vlasteer.narrator import Narration
from vlasteer.narrator import NarrationError
from vlasteer.narrator import NarrationFailure
from vlasteer.narrator import NarrationResult
from vlasteer.narrator import NarratorEpisode
from vlasteer.narrator import check_unique_ids
from vlasteer.narrator import most_frequent
from vlasteer.prompts import load_prompt


@dataclass(frozen=True)
class VLMNarratorConfig:
    """The VLM narrator: which endpoint, how many frames per request, and which prompts."""

    chat: ChatConfig = field(default_factory=ChatConfig)
    """The chat endpoint serving the VLM (the paper uses Molmo2-8B)."""
    decompose_frames: int = 8
    """Frames sent per video to ask for its decomposition (evenly spaced, first and last included)."""
    narrate_frames: int = 16
    """Most frames sent per video to label; longer videos are subsampled and labels spread to the rest."""
    max_subtasks: int = 8
    """A decomposition with more subtasks than this is treated as malformed."""
    repair_attempts: int = 1
    """Re-asks, quoting the parse error, before a video's reply is given up on."""
    system_prompt: str = ""
    """Optional system message sent before each request."""
    decompose_prompt: str = ""
    """Path of a template replacing the built-in ``narrator_decompose.txt`` ('' = built-in)."""
    narrate_prompt: str = ""
    """Path of a template replacing the built-in ``narrator_narrate.txt`` ('' = built-in)."""
    repair_prompt: str = ""
    """Path of a template replacing the built-in ``repair.txt`` ('' = built-in)."""

    def __post_init__(self) -> None:
        if self.decompose_frames < 1:
            raise ConfigError(f"decompose_frames must be >= 1, got {self.decompose_frames}")
        if self.narrate_frames < 1:
            raise ConfigError(f"narrate_frames must be >= 1, got {self.narrate_frames}")
        if self.max_subtasks < 1:
            raise ConfigError(f"max_subtasks must be >= 1, got {self.max_subtasks}")
        if self.repair_attempts < 0:
            raise ConfigError(f"repair_attempts must be >= 0, got {self.repair_attempts}")


def sample_indices(num_frames: int, k: int) -> np.ndarray:
    """(min(k, T),) evenly spaced frame indices, first and last included, increasing."""
    if num_frames <= k:
        return np.arange(num_frames)
    return np.unique(np.round(np.linspace(0, num_frames - 1, k)).astype(np.int64))


def spread_labels(sampled: np.ndarray, labels: Sequence[int], num_frames: int) -> np.ndarray:
    """(T,) label of every frame: that of the nearest sampled frame (ties go to the earlier one)."""
    frames = np.arange(num_frames)
    nearest = np.abs(frames[:, None] - sampled[None, :]).argmin(axis=1)
    return np.asarray(labels)[nearest]


def normalise(text: str) -> str:
    return re.sub(r"\s+", " ", str(text)).strip().rstrip(".").strip()


def parse_decomposition(reply: str, max_subtasks: int) -> tuple[str, ...]:
    """The subtask list in a decomposition reply; ``ValueError`` naming what is wrong."""
    value = extract_json(reply)
    if isinstance(value, dict):
        if "subtasks" not in value:
            raise ValueError(f'the JSON object has no "subtasks" key (keys: {sorted(value)})')
        value = value["subtasks"]
    if not isinstance(value, list) or not value:
        raise ValueError('"subtasks" must be a non-empty list of strings')
    subtasks = []
    for item in value:
        if isinstance(item, dict):  # {"subtask": "..."} or {"description": "..."}
            item = next((v for v in item.values() if isinstance(v, str)), None)
        if not isinstance(item, str) or not normalise(item):
            raise ValueError(f"subtask {item!r} is not a non-empty string")
        if "\n" in item.strip():
            raise ValueError(f"subtask {item!r} spans several lines; each subtask is one line")
        subtasks.append(normalise(item))
    if len(subtasks) > max_subtasks:
        raise ValueError(f"{len(subtasks)} subtasks is more than the {max_subtasks} allowed")
    keys = [s.lower() for s in subtasks]
    if len(set(keys)) != len(keys):
        raise ValueError("the same subtask is listed twice; list each subtask once")
    return tuple(subtasks)


def parse_labels(reply: str, decomposition: Sequence[str], count: int) -> list[int]:
    """``count`` 0-based subtask indices from a narration reply; ``ValueError`` naming what is wrong."""
    value = extract_json(reply)
    if isinstance(value, dict):
        if "labels" not in value:
            raise ValueError(f'the JSON object has no "labels" key (keys: {sorted(value)})')
        value = value["labels"]
    if not isinstance(value, list):
        raise ValueError('"labels" must be a list with one subtask number per image')
    if len(value) != count:
        raise ValueError(
            f'"labels" has {len(value)} entries but {count} images were sent; give one per image'
        )
    by_text = {normalise(s).lower(): i for i, s in enumerate(decomposition)}
    out = []
    for position, item in enumerate(value, start=1):
        index: int | None = None
        if isinstance(item, bool):
            index = None
        elif isinstance(item, int):
            index = item - 1
        elif isinstance(item, float) and item.is_integer():
            index = int(item) - 1
        elif isinstance(item, str):
            text = normalise(item).lower()
            index = int(text) - 1 if text.isdigit() else by_text.get(text)
        if index is None or not 0 <= index < len(decomposition):
            raise ValueError(
                f"label {item!r} for image {position} is not a subtask number between 1 and {len(decomposition)}"
            )
        out.append(index)
    return out


def _numbered(items: Sequence[str]) -> str:
    return "\n".join(f"{i}. {s}" for i, s in enumerate(items, start=1))


class VLMNarrator:
    """Narrates videos with a VLM behind an OpenAI-compatible endpoint, as in the paper's appendix."""

    def __init__(self, config: VLMNarratorConfig | None = None, *, client: ChatClient | None = None) -> None:
        self.config = config or VLMNarratorConfig()
        self.client = client or ChatClient(self.config.chat)
        cfg = self.config
        self._decompose = load_prompt(
            "narrator_decompose", cfg.decompose_prompt, ["instruction", "num_frames"]
        )
        self._narrate = load_prompt(
            "narrator_narrate", cfg.narrate_prompt, ["instruction", "subtasks", "num_frames"]
        )
        self._repair = load_prompt("repair", cfg.repair_prompt, ["error"])

    # -- the two stages -----------------------------------------------------------------------

    def decompose(self, episode: NarratorEpisode) -> tuple[str, ...]:
        """Stage 1 for one video; ``NarrationError`` naming the video when no usable answer comes."""
        indices = sample_indices(episode.num_frames, self.config.decompose_frames)
        text = self._decompose.render(
            instruction=episode.instruction, num_frames=len(indices), task=episode.task
        )
        return self._ask(
            episode,
            "decomposition",
            text,
            episode.frames[indices],
            lambda reply: parse_decomposition(reply, self.config.max_subtasks),
            '{"subtasks": ["...", "..."]}',
        )

    def label(self, episode: NarratorEpisode, decomposition: tuple[str, ...]) -> Narration:
        """Stage 3 for one video against its task's decomposition."""
        indices = sample_indices(episode.num_frames, self.config.narrate_frames)
        text = self._narrate.render(
            instruction=episode.instruction,
            subtasks=_numbered(decomposition),
            num_subtasks=len(decomposition),
            num_frames=len(indices),
            task=episode.task,
        )
        sampled = self._ask(
            episode,
            "narration",
            text,
            episode.frames[indices],
            lambda reply: parse_labels(reply, decomposition, len(indices)),
            f'{{"labels": [1, 1, 2]}} with exactly {len(indices)} numbers',
        )
        per_frame = spread_labels(indices, sampled, episode.num_frames)
        return Narration(
            episode.episode_id,
            episode.task,
            episode.instruction,
            decomposition,
            tuple(decomposition[i] for i in per_frame),
        )

    def narrate(self, episodes: Sequence[NarratorEpisode], *, progress: bool = False) -> NarrationResult:
        check_unique_ids(episodes)
        result = NarrationResult()
        proposals = self.client.map(self.decompose, episodes, progress=progress, desc="decompose")
        by_task: dict[str, list[tuple[str, ...]]] = {}
        for episode, proposal in zip(episodes, proposals, strict=True):
            by_task.setdefault(episode.task, [])
            if isinstance(proposal, BaseException):
                result.failures.append(
                    NarrationFailure(episode.episode_id, episode.task, "decompose", _message(proposal))
                )
            else:
                by_task[episode.task].append(proposal)

        for task, proposed in by_task.items():
            if not proposed:
                continue
            # Vote on a case-insensitive key, keep the first spelling seen of the winner.
            keys = [tuple(s.lower() for s in d) for d in proposed]
            winner, counts = most_frequent(keys)
            result.decompositions[task] = proposed[keys.index(winner)]
            result.votes[task] = {" | ".join(k): v for k, v in counts.items()}

        todo = [e for e in episodes if e.task in result.decompositions]
        for episode in episodes:
            if episode.task not in result.decompositions:
                result.failures.append(
                    NarrationFailure(
                        episode.episode_id,
                        episode.task,
                        "narrate",
                        f"episode {episode.episode_id!r}: no video of task {episode.task!r} gave a usable "
                        "decomposition, so there is nothing to narrate against (see the decompose failures)",
                    )
                )
        labelled = self.client.map(
            lambda e: self.label(e, result.decompositions[e.task]), todo, progress=progress, desc="narrate"
        )
        for episode, narration in zip(todo, labelled, strict=True):
            if isinstance(narration, BaseException):
                result.failures.append(
                    NarrationFailure(episode.episode_id, episode.task, "narrate", _message(narration))
                )
            else:
                result.narrations.append(narration)
        return result

    # -- one request with parse repair ----------------------------------------------------------

    def _ask(
        self,
        episode: NarratorEpisode,
        what: str,
        text: str,
        images: np.ndarray,
        parse: Callable[[str], Any],
        expected: str,
    ) -> Any:
        cfg = self.config
        messages: list[Message] = [system_message(cfg.system_prompt)] if cfg.system_prompt else []
        messages.append(user_message(text, list(images), image_format=cfg.chat.image_format))
        reply = ""
        error = ""
        for attempt in range(cfg.repair_attempts + 1):
            try:
                reply = self.client.complete(messages)
            except ChatError as err:
                raise NarrationError(
                    f"episode {episode.episode_id!r}: {what} request failed: {err}"
                ) from None
            try:
                return parse(reply)
            except ValueError as err:
                error = str(err)
            if attempt < cfg.repair_attempts:
                messages = [
                    *messages,
                    assistant_message(reply),
                    user_message(self._repair.render(error=error, format=expected)),
                ]
        excerpt = reply.strip().replace("\n", " ")
        excerpt = excerpt if len(excerpt) <= 200 else excerpt[:200] + "..."
        raise NarrationError(
            f"episode {episode.episode_id!r} (task {episode.task!r}): the VLM's {what} could not be used after "
            f"{cfg.repair_attempts} repair attempt(s): {error}. Last reply: {excerpt!r}"
        )


def _message(err: BaseException) -> str:
    return str(err) if str(err) else type(err).__name__
