"""The configuration of the one LFP training loop: ``TrainConfig``, its presets, and ``TrainSummary``.

``TrainConfig`` holds one fine-tuning run's hyperparameters (SFT or RFT); ``TRAIN_PRESETS`` names the
paper's tables and the built-in LFP's own values, and ``train_preset`` picks a backend's default for a
stage. ``TrainSummary`` is what a run reports back. The loop itself (``fit``, ``Trainable``,
``TrainsWithFit``) is in the sibling ``lfp_training.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from vlasteer.errors import ConfigError
from vlasteer.errors import check_name


@dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of one LFP fine-tuning run (SFT or RFT). Defaults are the paper's SFT table."""

    learning_rate: float = 1e-5
    """AdamW learning rate (paper: 1e-5 for both SFT and expert iteration)."""
    weight_decay: float = 0.01
    """AdamW decoupled weight decay (paper: 0.01 for SFT, 0 for expert iteration)."""
    batch_size: int = 1
    """Rows per optimiser step, no gradient accumulation (paper: 1)."""
    epochs: int = 1
    """Passes over the dataset (paper: 1)."""
    max_steps: int | None = None
    """Stop after this many optimiser steps in total (None: epochs decide)."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """Autocast precision: auto = bf16 on a GPU that supports it (paper: bfloat16), fp32 on CPU."""
    max_grad_norm: float | None = 1.0
    """Clip the global gradient norm to this (None: no clipping; 1.0 is the transformers Trainer default)."""
    warmup_steps: int = 0
    """Linear learning-rate warm-up steps; then ``schedule`` (the paper states no schedule)."""
    schedule: Literal["constant", "cosine"] = "constant"
    """The learning rate after warm-up: constant, or a cosine from ``learning_rate`` to 0 at the last step
    (the built-in VLA's own schedule). Beyond the paper; docs/lfp.md, "Random shifts and a cosine schedule"."""
    adam_betas: tuple[float, float] = (0.9, 0.999)
    """AdamW (beta1, beta2)."""
    seed: int = 0
    """Seeds the data order of every epoch (a resumed run sees the same order) and dropout."""
    checkpoint_every: int = 200
    """Write a resumable checkpoint every this many steps (and always at the end)."""
    keep_checkpoints: int = 2
    """How many step checkpoints to keep; older ones are deleted."""
    weight_average: float = 0.0
    """Decay of an exponential moving average of the trained weights, which the model takes at the end
    (0: off, the default). Beyond the paper; docs/lfp.md, "Weight averaging"."""
    threads: int = 1
    """torch CPU threads while training (restored afterwards). Weights are reproducible for a fixed count,
    and differ in the last bits between counts; 2 trains the built-in LFP about 1.5× as fast on a quiet
    2-core machine (docs/lfp.md, "Training on two threads")."""

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ConfigError(f"learning_rate must be a positive number, got {self.learning_rate}")
        if self.weight_decay < 0:
            raise ConfigError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.epochs < 1:
            raise ConfigError(f"epochs must be >= 1, got {self.epochs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1 or None, got {self.max_steps}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ConfigError(f"precision must be 'auto', 'bf16' or 'fp32', got {self.precision!r}")
        if self.max_grad_norm is not None and self.max_grad_norm <= 0:
            raise ConfigError(f"max_grad_norm must be positive or None, got {self.max_grad_norm}")
        if self.warmup_steps < 0:
            raise ConfigError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0 <= self.weight_average < 1:
            raise ConfigError(
                f"weight_average must be in [0, 1) (0 turns it off; 0.99 is a typical decay), got {self.weight_average}"
            )
        if self.schedule not in ("constant", "cosine"):
            raise ConfigError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if len(self.adam_betas) != 2 or not all(0 <= b < 1 for b in self.adam_betas):
            raise ConfigError(f"adam_betas must be two numbers in [0, 1), got {self.adam_betas}")
        if self.checkpoint_every < 1:
            raise ConfigError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.keep_checkpoints < 1:
            raise ConfigError(f"keep_checkpoints must be >= 1, got {self.keep_checkpoints}")

    def total_steps(self, num_rows: int) -> int:
        steps = math.ceil(num_rows / self.batch_size) * self.epochs
        return steps if self.max_steps is None else min(steps, self.max_steps)


TRAIN_PRESETS: dict[str, TrainConfig] = {
    # The paper's narrated fine-tuning table (Qwen3-VL-4B + LoRA).
    "sft": TrainConfig(learning_rate=1e-5, weight_decay=0.01, batch_size=1, epochs=1),
    # The paper's expert-iteration table: from the SFT checkpoint, no weight decay.
    "rft": TrainConfig(learning_rate=1e-5, weight_decay=0.0, batch_size=1, epochs=1),
    # Two steps, a checkpoint after each: the train-and-resume smoke test.
    "debug": TrainConfig(learning_rate=1e-5, batch_size=1, max_steps=2, checkpoint_every=1),
    # The built-in LFP starts from random weights rather than a pretrained VLM, so one epoch at 1e-5
    # with batch 1 teaches it nothing; these are the values it needs to learn D_nar on CPU in minutes.
    # The step caps bound CPU time on a large D_nar (bench/lfp_builtin.py: loss < 0.1 by ~200 steps).
    "builtin-sft": TrainConfig(learning_rate=1e-3, weight_decay=0.01, batch_size=32, epochs=4, max_steps=600),
    "builtin-rft": TrainConfig(learning_rate=3e-4, weight_decay=0.0, batch_size=32, epochs=2, max_steps=300),
}


STAGE_PRESETS: dict[str, dict[str, str]] = {
    "builtin": {"sft": "builtin-sft", "rft": "builtin-rft"},
    "qwen3vl": {"sft": "sft", "rft": "rft"},
}
"""Backend -> stage -> the ``TRAIN_PRESETS`` name it trains with by default."""


def train_preset(backend: str, stage: str) -> TrainConfig:
    """The default hyperparameters of ``stage`` ("sft" or "rft") for an LFP ``backend``."""
    stages = STAGE_PRESETS[check_name("LFP backend", backend, STAGE_PRESETS)]
    return TRAIN_PRESETS[stages[check_name("training stage", stage, stages)]]


@dataclass(frozen=True)
class TrainSummary:
    """What a training run did; ``losses`` covers every step, including ones restored on resume."""

    steps: int
    """Optimiser steps completed in total."""
    total_steps: int
    """Steps the run was configured for."""
    resumed_from: int
    """Step restored from a checkpoint at start (0: trained from scratch)."""
    losses: tuple[float, ...]
    """Mean target-token cross-entropy of each step."""
    target_tokens: int
    """Target tokens seen across all steps."""
    seconds: float
    """Wall time of this invocation (restored steps not included)."""
    checkpoint_dir: str | None = None
    """Where resumable checkpoints were written."""

    @property
    def first_loss(self) -> float:
        return self.losses[0] if self.losses else float("nan")

    @property
    def final_loss(self) -> float:
        return self.losses[-1] if self.losses else float("nan")
