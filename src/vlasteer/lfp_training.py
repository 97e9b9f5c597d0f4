"""The one training loop every LFP backend fine-tunes through.

``fit``: deterministic data order, AdamW from ``TrainConfig``, autocast where supported, checkpoints every
``checkpoint_every`` steps and resume from the newest one, a tqdm progress bar. A backend supplies only
its loss and which tensors are trainable (``Trainable``); ``TrainsWithFit`` gives it
``LanguagePolicy.train``. SFT and RFT both train with it (``TRAIN_PRESETS``, ``train_preset``).
``TrainConfig``, its presets and ``TrainSummary`` are in the sibling ``lfp_train_config.py``.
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
from pathlib import Path
from typing import Any
from typing import Protocol

import numpy as np

from vlasteer.environment import Observation
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfp_train_config import TrainSummary
from vlasteer.weight_average import WeightAverage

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
