"""Backends of the language feedback policy seam (``vlasteer.language_policy``), and training one into a directory.

- ``builtin``: a small VLM trained from scratch on CPU, the embedded default;
- ``qwen3vl``: Qwen3-VL with LoRA through transformers and peft, the paper's LFP.

``new_policy(backend)`` builds a fresh one; ``train_lfp`` trains one into an output directory, resumably.
SFT (``phases/sft.py``), its on-policy rounds, RFT and E3's π^RFT_s all train through ``train_lfp``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.language_policy import MANIFEST
from vlasteer.language_policy import LanguagePolicy
from vlasteer.language_policy import load
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfp_train_config import TrainSummary

TRAIN_STATE = "train_state"
"""``OUT/train_state``: the step checkpoints a cut-short training resumes from."""
SUMMARY = "train_summary.json"
"""``OUT/train_summary.json``: written last, so its presence means the training finished."""


def new_policy(
    backend: str,
    *,
    model: str = "Qwen/Qwen3-VL-4B-Instruct",
    device: str = "auto",
    seed: int = 0,
    vocabulary: Sequence[str] = (),
    state_dim: int = 0,
    history: bool = False,
    history_dropout: float = 0.0,
    augment_shift: int = 0,
    initial_view: bool = False,
    initial_fusion: str = "tokens",
) -> LanguagePolicy:
    """A freshly initialised LFP of ``backend``.

    ``state_dim`` > 0: the built-in LFP also reads a proprioceptive state of that length
    (``BuiltinLFPConfig.state_dim``); ``history``: it also reads the previous replan step's line
    (``BuiltinLFPConfig.history``); ``augment_shift``: it trains on randomly shifted views
    (``BuiltinLFPConfig.augment_shift``); ``initial_view``: it also reads the episode's first agent view
    (``BuiltinLFPConfig.initial_view``), fused as ``initial_fusion`` says. Qwen3-VL reads images and the task
    only and refuses all four.

    ``vocabulary``: texts whose words the untrained policy can say. The built-in LFP's output layer
    scores only tokens it was trained on or given here (``lfps/builtin.py``); Qwen3-VL's is its
    tokenizer's, so it ignores them.
    """
    if backend == "builtin":
        from vlasteer.lfps.builtin import BuiltinLFP
        from vlasteer.lfps.builtin_config import BuiltinLFPConfig

        cfg = BuiltinLFPConfig(
            device=device,
            seed=seed,
            state_dim=state_dim,
            history=history,
            history_dropout=history_dropout,
            augment_shift=augment_shift,
            initial_view=initial_view,
            initial_fusion=initial_fusion,
        )
        lfp = BuiltinLFP(cfg)
        if vocabulary:
            lfp.extend_output_vocabulary(vocabulary)
        return lfp
    if backend == "qwen3vl":
        from vlasteer.lfps.qwen3vl import Qwen3VLLFP
        from vlasteer.lfps.qwen3vl import Qwen3VLLFPConfig

        if state_dim or history or augment_shift or initial_view:
            raise ConfigError(
                "the qwen3vl LFP reads images and the task only (as in the paper); set sft.proprio, "
                "sft.history and sft.initial_view false and sft.augment_shift 0 for it"
            )
        return Qwen3VLLFP(Qwen3VLLFPConfig(model=model, device=device, seed=seed))
    raise ConfigError(f"unknown LFP backend {backend!r}; use 'builtin' or 'qwen3vl'")


def is_complete(out: Path) -> bool:
    """A training output is complete when the policy and its summary are both written."""
    return (out / MANIFEST).is_file() and (out / SUMMARY).is_file()


def train_lfp(
    dataset: LanguageDataset,
    out: str | Path,
    train: TrainConfig,
    *,
    backend: str = "builtin",
    model: str = "Qwen/Qwen3-VL-4B-Instruct",
    init: str | Path | None = None,
    device: str = "auto",
    restart: bool = False,
    progress: bool = True,
    state_dim: int = 0,
    history: bool = False,
    history_dropout: float = 0.0,
    augment_shift: int = 0,
    initial_view: bool = False,
    initial_fusion: str = "tokens",
) -> TrainSummary:
    """Train an LFP on ``dataset`` into ``out``, resuming from ``out/train_state`` when a run was cut short.

    ``init`` loads a saved LFP to start from (RFT from the SFT checkpoint); otherwise a fresh
    ``backend`` policy is built (reading a state of ``state_dim`` and the previous line with ``history``, see ``new_policy``). A complete ``out`` is returned as is unless ``restart``.
    """
    out = Path(out)
    if restart and out.exists():
        shutil.rmtree(out)
    if is_complete(out):
        data = json.loads((out / SUMMARY).read_text())
        fields = {f.name for f in dataclasses.fields(TrainSummary)}
        data = {k: v for k, v in data.items() if k in fields}
        data["losses"] = tuple(data.get("losses", ()))
        return TrainSummary(**data)
    if (out / MANIFEST).is_file():
        # a policy without a summary: the final save was cut; redo it from the last step checkpoint
        (out / MANIFEST).unlink()
    policy = (
        load(init, device=device)
        if init is not None
        else new_policy(
            backend,
            model=model,
            device=device,
            seed=train.seed,
            state_dim=state_dim,
            history=history,
            history_dropout=history_dropout,
            augment_shift=augment_shift,
            initial_view=initial_view,
            initial_fusion=initial_fusion,
        )
    )
    summary = policy.train(dataset, train, checkpoint_dir=out / TRAIN_STATE, progress=progress)
    policy.save(out)
    write_json(out / SUMMARY, summary)
    return summary
