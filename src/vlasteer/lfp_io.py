"""What an LFP reads and says: the observation keys, the input check, and the one-line output rule.

Shared by the seam (``vlasteer.language_policy``), the dataset (``vlasteer.language_dataset``) and every
backend, so each of them can import it without importing the others.
"""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import VlasteerError

MAX_LINE_CHARS = 200
"""Generated lines are cut to at most this many characters (pi0.5 truncates prompts at 200 tokens,
and a character is never more than a token, so a line this long always fits)."""

IMAGE_KEYS = ("agent_image", "wrist_image")
"""The observation entries an LFP reads: (B, S, S, 3) uint8 each."""
PREVIOUS_LINE = "previous_line"
"""Observation key of the line the language source gave at the episode's previous replan step, (B,)
strings ("" at the first step). ``ClosedLoopLFP`` adds it; only an LFP trained with ``sft.history`` reads it,
and one that does takes a missing key as the first step of an episode (the gate's o_0)."""
INITIAL_IMAGE = "initial_agent_image"
"""Observation key of the agent view at the episode's first replan step, (B, S, S, 3) uint8. ``ClosedLoopLFP``
adds it; only an LFP trained with ``sft.initial_view`` reads it, and one that does takes a missing key as
the first step of an episode (the current agent view is then the first one)."""


def clean_line(text: str, max_chars: int = MAX_LINE_CHARS) -> str:
    """One prompt-safe line: ``_``, newlines and tabs -> spaces, whitespace collapsed, cut at a word boundary."""
    line = " ".join(text.replace("_", " ").split())
    if len(line) <= max_chars:
        return line
    head = line[: max_chars + 1]
    if " " not in head:  # one 200-character "word" has no boundary to cut at; a hard cut beats nothing
        return line[:max_chars]
    return head.rsplit(" ", 1)[0].rstrip()


def check_inputs(observations: Observation, tasks: Sequence[str]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Validate a batch and return (agent (B,S,S,3) uint8, wrist (B,S,S,3) uint8, tasks)."""
    if isinstance(tasks, str):
        raise VlasteerError("tasks must be a list of strings, one per observation row, not a single string")
    tasks = list(tasks)
    if not isinstance(observations, Mapping):
        raise VlasteerError(f"observations must be a dict of arrays, got {type(observations).__name__}")
    images = []
    for key in IMAGE_KEYS:
        if key not in observations:
            raise VlasteerError(
                f"observations lack {key!r} (have {sorted(observations)}); an LFP reads {', '.join(IMAGE_KEYS)}"
            )
        arr = np.asarray(observations[key])
        if arr.ndim != 4 or arr.shape[-1] != 3:
            raise VlasteerError(f"observations[{key!r}] must be (B, S, S, 3) RGB, got shape {arr.shape}")
        if arr.dtype != np.uint8:
            raise VlasteerError(f"observations[{key!r}] must be uint8 (0..255), got {arr.dtype}")
        images.append(arr)
    agent, wrist = images
    if not len(agent) == len(wrist) == len(tasks):
        raise VlasteerError(
            f"batch sizes disagree: {len(agent)} agent images, {len(wrist)} wrist images, {len(tasks)} tasks"
        )
    for i, t in enumerate(tasks):
        if not isinstance(t, str) or not t.strip():
            raise VlasteerError(f"task {i} must be a non-empty string, got {t!r}")
    return agent, wrist, tasks
