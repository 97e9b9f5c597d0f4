"""The built-in VLA's behaviour-cloning config (``vlasteer train-vla``, ``vlas/builtin/train.py``), its presets,
and the episode-seed space its demos use (``probe-vla`` and the run seed blocks sit above it)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from vlasteer.errors import ConfigError

# Episode seeds for training demos live below this; probe-vla evaluates on seeds above it.
TRAIN_SEED_SPACE = 1_000_000


@dataclass(frozen=True)
class VLATrainConfig:
    """Behaviour cloning of the built-in VLA."""

    out: Path = Path("runs/vla/tabletop_vla.pt")
    """Where to write the checkpoint (a JSON training summary is written beside it)."""
    seed: int = 0
    """Seeds demos, initialisation, batch order and flow noise."""
    task_episodes: int = 3
    """Expert episodes per training task labelled with the nominal task instruction."""
    subtask_episodes: int = 16
    """Expert episodes per training task labelled with subtask instructions (tasks with vla_subtask_data only)."""
    no_subtask_episodes: int = 8
    """Nominal-instruction episodes for tasks *without* subtask data (instead of task_episodes)."""
    expert_noise: float = 0.3
    """Noise of the scripted expert while collecting demos (more noise: more recovery data, less precise demos)."""
    record_every: int = 2
    """Record one training sample every this many control steps."""
    steps: int = 1200
    """Optimiser steps."""
    batch_size: int = 128
    """Samples per optimiser step."""
    flow_repeats: int = 2
    """Flow-matching (noise, time) draws per sample per step; cheap, the image encoders run once."""
    lr: float = 1e-3
    """Peak AdamW learning rate (linear warm-up, cosine decay to 5%)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    image_size: int = 64
    """Camera resolution the VLA is trained (and must be run) at."""
    channels: tuple[int, ...] = (16, 32, 48, 64)
    """Conv channels per stage of each image encoder."""
    width: int = 256
    """Width of the fusion network and velocity-field MLP."""
    flow_steps: int = 10
    """Euler steps when sampling a chunk."""
    augment: bool = True
    """pi0-style image augmentation on the nominal scene's images: agent view random crop-scale (0.95-1.05),
    shift (+-3 px) and rotation (+-5 deg); both views brightness 0.3, contrast 0.4, saturation 0.5 jitter."""
    val_fraction: float = 0.05
    """Fraction of episodes held out to report a validation loss."""
    threads: int = 1
    """torch CPU threads (results are reproducible for a fixed thread count)."""
    tasks: tuple[str, ...] = ()
    """Train only on these tasks (default: every task with split == 'train')."""
    progress: bool = True
    """Show tqdm progress bars."""

    def __post_init__(self) -> None:
        for name in ("task_episodes", "subtask_episodes", "no_subtask_episodes"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("record_every", "steps", "batch_size", "flow_repeats", "threads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.task_episodes + self.subtask_episodes < 1:
            raise ConfigError(
                "task_episodes + subtask_episodes must be >= 1: there would be no demonstrations"
            )
        if not 0.0 <= self.val_fraction < 0.5:
            raise ConfigError(f"val_fraction must be in [0, 0.5), got {self.val_fraction}")
        if not self.lr > 0:
            raise ConfigError(f"lr must be positive, got {self.lr}")
        if max(self.task_episodes, self.subtask_episodes, self.no_subtask_episodes) > TRAIN_SEED_SPACE // 128:
            raise ConfigError(
                "too many episodes per task for the training seed space; lower task/subtask_episodes"
            )


PRESETS: dict[str, VLATrainConfig] = {
    "default": VLATrainConfig(),
    "debug": VLATrainConfig(
        task_episodes=1, subtask_episodes=1, steps=2, batch_size=8, val_fraction=0.0, progress=False
    ),
}
