"""The language feedback policy (LFP) seam: observation + task -> one line of language for the VLA.

An LFP is queried at every replan step. Its contract:

- ``generate(observations, tasks) -> list[str]``: greedy decoding, one clean line per row (see ``lfp_io``,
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
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name
from vlasteer.language_dataset import LanguageDataset
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfp_train_config import TrainSummary

MANIFEST = "lfp.json"
"""Every saved LFP directory holds this file: ``{"backend": NAME, ...}``; ``load`` dispatches on it."""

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
