"""The language feedback policy (LFP) seam: observation + task -> one line of language for the VLA.

An LFP is queried at every replan step. Its contract:

- ``generate(observations, tasks) -> list[str]``: greedy decoding, one clean line per row (see
  ``clean_line``: ``_`` and newlines become spaces, whitespace collapses, long output is cut at a
  word boundary), so the result can go straight into a pi0.5 prompt;
- ``features(observations, tasks) -> (B, d) float32``: the final hidden state after the whole prompt,
  the input of the improvement head (each backend documents which token);
- ``train(dataset, hyperparameters) -> TrainSummary``: token cross-entropy on the target only, used
  by narrated fine-tuning (SFT) and rejection fine-tuning (RFT) alike;
- ``save(path)`` and the module-level ``load(path)``.

Both backends (``lfps/builtin.py``, ``lfps/qwen3vl.py``) train through the one loop in
``vlasteer.lfp_training.fit``, on a ``vlasteer.language_dataset.LanguageDataset``.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Mapping
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

if TYPE_CHECKING:  # the protocol's annotations only: both modules import this one
    from vlasteer.language_dataset import LanguageDataset
    from vlasteer.lfp_training import TrainConfig
    from vlasteer.lfp_training import TrainSummary

MANIFEST = "lfp.json"
"""Every saved LFP directory holds this file: ``{"backend": NAME, ...}``; ``load`` dispatches on it."""

MAX_LINE_CHARS = 200
"""Generated lines are cut to at most this many characters (pi0.5 truncates prompts at 200 tokens,
and a character is never more than a token, so a line this long always fits)."""

IMAGE_KEYS = ("agent_image", "wrist_image")
"""The observation entries an LFP reads: (B, S, S, 3) uint8 each."""
PREVIOUS_LINE = "previous_line"
"""Observation key of the line the language source gave at the episode's previous replan step, (B,)
strings ("" at the first step). ``ClosedLoopLFP`` adds it; only an LFP trained with ``sft.history`` reads it,
and one that does takes a missing key as the first step of an episode (the gate's o_0)."""

BACKENDS: dict[str, str] = {
    "builtin": "vlasteer.lfps.builtin:BuiltinLFP",
    "qwen3vl": "vlasteer.lfps.qwen3vl:Qwen3VLLFP",
}
"""Backend name -> ``module:Class``; the class has ``load(path, **overrides)``."""


# --------------------------------------------------------------------------------------------------
# The protocol


@runtime_checkable
class LanguagePolicy(Protocol):
    @property
    def feature_dim(self) -> int:
        """d, the width of ``features``."""
        ...

    def generate(self, observations: Observation, tasks: Sequence[str]) -> list[str]:
        """Greedy one-line language for each of B rows (``observations`` holds ``IMAGE_KEYS``)."""
        ...

    def features(self, observations: Observation, tasks: Sequence[str]) -> np.ndarray:
        """(B, d) float32: the final hidden state after the whole prompt."""
        ...

    def train(
        self,
        dataset: LanguageDataset,
        hyperparameters: TrainConfig,
        *,
        checkpoint_dir: str | Path | None = None,
        progress: bool = True,
    ) -> TrainSummary:
        """Minimise token cross-entropy of ``dataset.target`` given observation and task."""
        ...

    def save(self, path: str | Path) -> Path:
        """Write a directory that ``load(path)`` restores exactly (same generate and features)."""
        ...


def load(path: str | Path, **overrides: Any) -> LanguagePolicy:
    """Load a saved LFP of any backend; ``overrides`` (e.g. ``device="cuda"``) go to the backend."""
    path = Path(path)
    manifest_file = path / MANIFEST
    if not manifest_file.is_file():
        raise VlasteerError(
            f"{path} is not a saved language feedback policy (no {MANIFEST}); "
            "pass the directory written by `vlasteer sft` or LanguagePolicy.save"
        )
    try:
        manifest = json.loads(manifest_file.read_text())
    except json.JSONDecodeError as err:
        raise VlasteerError(f"{manifest_file} is not valid JSON ({err}); re-save the policy") from err
    backend = check_name("LFP backend", str(manifest.get("backend")), BACKENDS)
    return backend_class(backend).load(path, **overrides)


def backend_class(name: str) -> type:
    module, _, cls = BACKENDS[check_name("LFP backend", name, BACKENDS)].partition(":")
    return getattr(importlib.import_module(module), cls)


def write_manifest(path: Path, backend: str, **fields: Any) -> None:
    from vlasteer.config import write_json

    write_json(path / MANIFEST, {"backend": backend, **fields})


def read_manifest(path: str | Path, backend: str) -> dict[str, Any]:
    manifest = json.loads((Path(path) / MANIFEST).read_text())
    if manifest.get("backend") != backend:
        raise VlasteerError(
            f"{path} holds a {manifest.get('backend')!r} LFP, not {backend!r}; load it with vlasteer.language_policy.load"
        )
    return manifest


# --------------------------------------------------------------------------------------------------
# Inputs and outputs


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
