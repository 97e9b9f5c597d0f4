"""The one training loop every LFP backend fine-tunes through, and its configuration.

``fit``: deterministic data order, AdamW from ``TrainConfig``, autocast where supported, checkpoints every
``checkpoint_every`` steps and resume from the newest one, a tqdm progress bar. A backend supplies only
its loss and which tensors are trainable (``Trainable``); ``TrainsWithFit`` gives it
``LanguagePolicy.train``. SFT and RFT both train with it (``TRAIN_PRESETS``, ``train_preset``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from typing import Literal
from typing import Protocol

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name
from vlasteer.language_dataset import LanguageDataset
from vlasteer.weight_average import WeightAverage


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


# --------------------------------------------------------------------------------------------------
# The shared training loop


class Trainable(Protocol):
    """What ``fit`` needs of a backend: its loss and its trainable tensors."""

    @property
    def device(self) -> Any:  # torch.device
        ...

    def trainable_parameters(self) -> list[Any]:  # list[torch.nn.Parameter]
        ...

    def set_training(self, training: bool) -> None: ...

    def loss(
        self, observations: Observation, tasks: Sequence[str], targets: Sequence[str]
    ) -> tuple[Any, int]:
        """(mean cross-entropy over the batch's target tokens, as a scalar tensor; number of target tokens)."""
        ...

    def trainable_state(self) -> dict[str, Any]:
        """The tensors a checkpoint must hold to restore training (LoRA weights, or all weights)."""
        ...

    def load_trainable_state(self, state: Mapping[str, Any]) -> None: ...


def autocast_dtype(precision: str, device: Any) -> Any:
    """The torch dtype to autocast to, or None for fp32."""
    import torch

    device = torch.device(device)
    if precision == "fp32":
        return None
    if device.type == "cuda":
        if torch.cuda.is_bf16_supported():
            return torch.bfloat16
        if precision == "bf16":
            raise ConfigError(
                "precision 'bf16' was asked for but this GPU does not support bfloat16; use 'fp32'"
            )
        return None
    if precision == "bf16":
        return torch.bfloat16  # CPU autocast supports bf16, it is just slow
    return None


def _epoch_order(num_rows: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(num_rows)


def _step_rows(num_rows: int, config: TrainConfig, step: int) -> np.ndarray:
    """Row indices of optimiser step ``step`` (0-based); a pure function, so resume needs no RNG state."""
    per_epoch = math.ceil(num_rows / config.batch_size)
    epoch, k = divmod(step, per_epoch)
    order = _epoch_order(num_rows, config.seed, epoch)
    return order[k * config.batch_size : (k + 1) * config.batch_size]


def _checkpoints(checkpoint_dir: Path) -> list[tuple[int, Path]]:
    found = []
    for p in checkpoint_dir.glob("step_*"):
        if p.is_dir() and (p / "state.json").is_file() and p.name[5:].isdigit():
            found.append((int(p.name[5:]), p))
    return sorted(found)


def learning_rate(config: TrainConfig, step: int, total: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based) of ``total``: warm-up, then ``config.schedule``."""
    if config.warmup_steps and step < config.warmup_steps:
        return config.learning_rate * (step + 1) / config.warmup_steps
    if config.schedule == "cosine":
        done = (step - config.warmup_steps) / max(1, total - config.warmup_steps)
        return config.learning_rate * 0.5 * (1.0 + math.cos(math.pi * done))
    return config.learning_rate


def _resume_key(dataset: LanguageDataset, config: TrainConfig) -> dict[str, Any]:
    # max_steps and checkpoint cadence may change between runs; anything that changes the maths may not
    keep = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    for name in ("max_steps", "checkpoint_every", "keep_checkpoints", "threads"):
        keep.pop(name)
    if config.schedule == "constant":
        keep.pop("schedule")  # checkpoints made before the field existed still resume
    else:  # a cosine's learning rate at step k depends on the total
        keep["total_steps"] = config.total_steps(len(dataset))
    if not config.weight_average:
        keep.pop("weight_average")  # the same
    return {"dataset": dataset.fingerprint(), "rows": len(dataset), "config": keep}


def fit(
    model: Trainable,
    dataset: LanguageDataset,
    config: TrainConfig,
    *,
    checkpoint_dir: str | Path | None = None,
    progress: bool = True,
    desc: str = "train LFP",
) -> TrainSummary:
    """Train ``model`` on ``dataset`` by target-token cross-entropy; resume from ``checkpoint_dir`` if it holds a checkpoint.

    A checkpoint (``step_NNNNNNN/``) holds the trainable tensors, the optimiser state, the torch
    RNG and the per-step losses; the data order is a function of (seed, epoch), so a run killed at
    any moment and started again continues from the newest checkpoint and ends with the same
    weights as a run that was never interrupted.
    """
    import torch
    from tqdm.auto import tqdm

    from vlasteer.config import to_jsonable

    if len(dataset) == 0:
        raise VlasteerError("the training dataset is empty; nothing to train on")
    total = config.total_steps(len(dataset))
    params = model.trainable_parameters()
    if not params:
        raise VlasteerError("the model has no trainable parameters")
    optimizer = torch.optim.AdamW(
        params,
        lr=config.learning_rate,
        weight_decay=config.weight_decay,
        betas=tuple(config.adam_betas),
    )

    average = WeightAverage(params, config.weight_average) if config.weight_average else None
    losses: list[float] = []
    tokens = 0
    start = 0
    rng_state = None
    key = _resume_key(dataset, config)
    ckpt_root = Path(checkpoint_dir) if checkpoint_dir is not None else None
    if ckpt_root is not None:
        ckpt_root.mkdir(parents=True, exist_ok=True)
        found = _checkpoints(ckpt_root)
        if found:
            step, path = found[-1]
            state = json.loads((path / "state.json").read_text())
            if state.get("resume_key") != to_jsonable(key):
                raise VlasteerError(
                    f"the checkpoint in {ckpt_root} was made with other data or hyperparameters; "
                    "point the run at a fresh output directory, or delete the old one to start over"
                )
            model.load_trainable_state(
                torch.load(path / "trainable.pt", map_location="cpu", weights_only=True)
            )
            optimizer.load_state_dict(
                torch.load(path / "optimizer.pt", map_location="cpu", weights_only=True)
            )
            rng_state = torch.load(path / "rng.pt", weights_only=True)
            if (path / "cuda_rng.pt").is_file() and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(torch.load(path / "cuda_rng.pt", weights_only=True))
            if average is not None:
                average.load(path)
            start, losses, tokens = step, list(state["losses"]), int(state["target_tokens"])
    if start == 0:
        torch.manual_seed(config.seed)
    else:  # dropout continues from the exact random stream the killed run had reached
        torch.set_rng_state(rng_state)

    def save_checkpoint(step: int) -> None:
        assert ckpt_root is not None
        final = ckpt_root / f"step_{step:07d}"
        tmp = ckpt_root / f".tmp_step_{step:07d}_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        torch.save({k: v.detach().cpu() for k, v in model.trainable_state().items()}, tmp / "trainable.pt")
        torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
        torch.save(torch.get_rng_state(), tmp / "rng.pt")
        if torch.device(model.device).type == "cuda":  # dropout on a GPU draws from the CUDA generator
            torch.save(torch.cuda.get_rng_state_all(), tmp / "cuda_rng.pt")
        if average is not None:
            average.save(tmp)
        (tmp / "state.json").write_text(
            json.dumps(
                {
                    "step": step,
                    "total_steps": total,
                    "losses": losses,
                    "target_tokens": tokens,
                    "resume_key": to_jsonable(key),
                },
                indent=1,
            )
        )
        shutil.rmtree(final, ignore_errors=True)
        tmp.rename(final)  # the step directory appears whole or not at all
        for _, old in _checkpoints(ckpt_root)[: -config.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)

    dtype = autocast_dtype(config.precision, model.device)
    device_type = torch.device(model.device).type
    t0 = time.perf_counter()
    model.set_training(True)
    bar = tqdm(total=total, initial=start, desc=desc, disable=not progress, dynamic_ncols=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        for step in range(start, total):
            rows = _step_rows(len(dataset), config, step)
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(config, step, total)
            optimizer.zero_grad(set_to_none=True)
            with torch.autocast(device_type=device_type, dtype=dtype, enabled=dtype is not None):
                loss, n_tokens = model.loss(
                    dataset.observations(rows),
                    [dataset.task[i] for i in rows],
                    [dataset.target[i] for i in rows],
                )
            if not torch.isfinite(loss):
                raise VlasteerError(
                    f"training loss became {loss.item()} at step {step}; lower learning_rate or use precision fp32"
                )
            loss.backward()
            if config.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
            optimizer.step()
            if average is not None:
                average.update()
            losses.append(float(loss.detach()))
            tokens += int(n_tokens)
            bar.update(1)
            bar.set_postfix(loss=f"{losses[-1]:.3f}")
            done = step + 1
            if ckpt_root is not None and (done % config.checkpoint_every == 0 or done == total):
                save_checkpoint(done)
        if average is not None:  # checkpoints hold the raw weights and the average; the model ends averaged
            average.apply()
    finally:
        torch.set_num_threads(threads)
        bar.close()
        model.set_training(False)
    return TrainSummary(
        steps=total,
        total_steps=total,
        resumed_from=start,
        losses=tuple(losses),
        target_tokens=tokens,
        seconds=time.perf_counter() - t0,
        checkpoint_dir=None if ckpt_root is None else str(ckpt_root),
    )


class TrainsWithFit:
    """``LanguagePolicy.train`` through the one training loop (``fit``), shared by every backend; a
    backend only names its progress bar (``train_desc``)."""

    train_desc = "train LFP"

    def train(
        self,
        dataset: LanguageDataset,
        hyperparameters: TrainConfig,
        *,
        checkpoint_dir: str | Path | None = None,
        progress: bool = True,
    ) -> TrainSummary:
        return fit(
            self,
            dataset,
            hyperparameters,
            checkpoint_dir=checkpoint_dir,
            progress=progress,
            desc=self.train_desc,
        )
