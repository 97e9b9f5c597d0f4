"""``vlasteer sft``: narrated fine-tuning, pi^SFT = argmax E_{D_nar} log pi(l | o, task).

Usage:
    vlasteer sft --run DIR                       # built-in LFP on DIR/datasets/D_nar.npz
    vlasteer sft --run DIR --preset qwen --model /path/to/Qwen3-VL-4B-Instruct
    vlasteer sft --data D.npz --out CKPT --preset debug   # two steps, then rerun: it resumes

Reads the narrated dataset (a ``LanguageDataset`` ``.npz``: ``--data``, or ``RUN/datasets/D_nar.npz``),
trains the LFP and writes it to ``--out`` (default ``RUN/checkpoints/lfp_sft``), loadable with
``vlasteer.language_policy.load``. Resumable checkpoints go to ``OUT/train_state``; kill the
command at any moment and run it again to continue from the last checkpoint step. A finished
output directory is left alone (pass ``--restart`` to train again from scratch).

``train_lfp`` is the same procedure as a function; ``vlasteer rft`` reuses it from the SFT checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Literal

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.language_policy import MANIFEST
from vlasteer.language_policy import TRAIN_PRESETS
from vlasteer.language_policy import LanguageDataset
from vlasteer.language_policy import LanguagePolicy
from vlasteer.language_policy import TrainConfig
from vlasteer.language_policy import TrainSummary
from vlasteer.language_policy import dataset_path
from vlasteer.language_policy import load

TRAIN_STATE = "train_state"
SUMMARY = "train_summary.json"


@dataclass(frozen=True)
class SFTConfig:
    """Narrated fine-tuning of the language feedback policy."""

    run: Path | None = None
    """Run directory: reads RUN/datasets/D_nar.npz, writes RUN/checkpoints/lfp_sft."""
    data: Path | None = None
    """The narrated dataset (.npz written by LanguageDataset.save); overrides the run directory's."""
    out: Path | None = None
    """Where the trained LFP goes (default RUN/checkpoints/lfp_sft)."""
    backend: Literal["builtin", "qwen3vl"] = "builtin"
    """Which LFP to train: the built-in small VLM, or Qwen3-VL with LoRA."""
    model: str = "Qwen/Qwen3-VL-4B-Instruct"
    """Qwen3-VL checkpoint directory or hub id (qwen3vl backend only)."""
    init: Path | None = None
    """Start from this saved LFP instead of a fresh one (RFT starts from the SFT checkpoint)."""
    device: str = "auto"
    """Torch device for the LFP: auto, cpu, cuda, cuda:1, ..."""
    train: TrainConfig = field(default_factory=lambda: TRAIN_PRESETS["builtin-sft"])
    """Optimisation hyperparameters."""
    restart: bool = False
    """Delete an existing output directory (finished or not) and train from scratch."""
    progress: bool = True
    """Show a progress bar."""
    json: Path | None = None
    """Also write the training summary to this JSON file."""


PRESETS: dict[str, SFTConfig] = {
    # The embedded default: the built-in LFP, trained on CPU in minutes.
    "builtin": SFTConfig(backend="builtin", train=TRAIN_PRESETS["builtin-sft"]),
    # The paper: Qwen3-VL + LoRA with the narrated fine-tuning table's hyperparameters.
    "qwen": SFTConfig(backend="qwen3vl", train=TRAIN_PRESETS["sft"]),
    # Two steps with a checkpoint after each; run it twice to see the resume.
    "debug": SFTConfig(backend="builtin", train=TRAIN_PRESETS["debug"]),
}


def new_policy(
    backend: str, *, model: str = "Qwen/Qwen3-VL-4B-Instruct", device: str = "auto", seed: int = 0
) -> LanguagePolicy:
    """A freshly initialised LFP of ``backend``."""
    if backend == "builtin":
        from vlasteer.lfps.builtin import BuiltinLFP
        from vlasteer.lfps.builtin import BuiltinLFPConfig

        return BuiltinLFP(BuiltinLFPConfig(device=device, seed=seed))
    if backend == "qwen3vl":
        from vlasteer.lfps.qwen3vl import Qwen3VLLFP
        from vlasteer.lfps.qwen3vl import Qwen3VLLFPConfig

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
) -> TrainSummary:
    """Train an LFP on ``dataset`` into ``out``, resuming from ``out/train_state`` when a run was cut short.

    ``init`` loads a saved LFP to start from (RFT from the SFT checkpoint); otherwise a fresh
    ``backend`` policy is built. A complete ``out`` is returned as is unless ``restart``.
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
        else new_policy(backend, model=model, device=device, seed=train.seed)
    )
    summary = policy.train(dataset, train, checkpoint_dir=out / TRAIN_STATE, progress=progress)
    policy.save(out)
    write_json(out / SUMMARY, summary)
    return summary


def main(argv: list[str]) -> int:
    cfg = parse(
        SFTConfig,
        argv,
        prog="vlasteer sft",
        description="Narrated fine-tuning: train the language feedback policy on D_nar (kill and rerun to resume).",
        presets=PRESETS,
        default_preset="builtin",
    )
    if cfg.run is None and (cfg.data is None or cfg.out is None):
        raise ConfigError("pass --run DIR, or both --data PATH and --out DIR")
    data = cfg.data if cfg.data is not None else dataset_path(cfg.run, "nar")
    out = cfg.out if cfg.out is not None else Path(cfg.run) / "checkpoints" / "lfp_sft"
    if cfg.init is not None and not (Path(cfg.init) / MANIFEST).is_file():
        raise VlasteerError(f"--init {cfg.init} is not a saved LFP directory (no {MANIFEST})")
    if is_complete(out) and not cfg.restart:
        print(f"vlasteer sft: {out} is already trained; pass --restart to train again")
    if cfg.backend == "qwen3vl" and cfg.train == TRAIN_PRESETS["builtin-sft"]:
        print(
            "vlasteer sft: note: training Qwen3-VL with the built-in LFP's hyperparameters; "
            "--preset qwen gives the paper's (lr 1e-5, batch 1)"
        )
    dataset = LanguageDataset.load(data)
    summary = train_lfp(
        dataset,
        out,
        cfg.train,
        backend=cfg.backend,
        model=cfg.model,
        init=cfg.init,
        device=cfg.device,
        restart=cfg.restart,
        progress=cfg.progress,
    )
    resumed = f", resumed from step {summary.resumed_from}" if summary.resumed_from else ""
    print(
        f"vlasteer sft: {summary.steps} steps on {len(dataset)} rows{resumed}; "
        f"loss {summary.first_loss:.3f} -> {summary.final_loss:.3f}; LFP saved to {out}"
    )
    if cfg.json is not None:
        write_json(cfg.json, {"out": str(out), "rows": len(dataset), **dataclasses.asdict(summary)})
    return 0
