"""The improvement head's configuration (``improvement_head.MLPImprovementHead``, ``improvement_ensemble``);
its defaults are the paper's (table "improvement predictor hyperparameters")."""

from __future__ import annotations

import math
from dataclasses import dataclass

from vlasteer.errors import ConfigError


@dataclass(frozen=True)
class ImprovementHeadConfig:
    """The improvement head and its training; defaults are the paper's."""

    hidden: int = 64
    """Width of the one hidden layer (d → hidden → 1)."""
    dropout: float = 0.1
    """Dropout after the hidden ReLU, active in training only."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 1e-3
    """Adam weight decay (L2, as torch.optim.Adam applies it)."""
    max_epochs: int = 200
    """Upper bound on training epochs."""
    patience: int = 20
    """Stop after this many epochs without a lower validation MSE; the best epoch's weights are kept."""
    val_fraction: float = 0.2
    """Share of D_Δ held out (seeded) for early stopping and the reported metrics."""
    batch_size: int = 32
    """Minibatch size (the paper does not state one; D_Δ is small)."""
    seed: int = 0
    """Seeds the validation split, the initial weights, dropout and batch order."""
    ensemble: int = 1
    """Beyond the paper: heads fitted with seeds seed, seed + 1, ... (``improvement_ensemble``); 1 is the paper's."""
    ensemble_spread: float = 0.0
    """With ``ensemble`` > 1, ψ = mean − ensemble_spread × sd of the heads' predictions (0: their mean)."""

    def __post_init__(self) -> None:
        if self.ensemble < 1:
            raise ConfigError(f"ensemble must be at least 1 head, got {self.ensemble}.")
        if not (self.ensemble_spread >= 0.0 and math.isfinite(self.ensemble_spread)):
            raise ConfigError(f"ensemble_spread must be a finite number >= 0, got {self.ensemble_spread}.")
        if self.hidden < 1:
            raise ConfigError(f"hidden must be a positive width, got {self.hidden}.")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}.")
        if not self.lr > 0.0:
            raise ConfigError(f"lr must be positive, got {self.lr}.")
        if self.weight_decay < 0.0:
            raise ConfigError(f"weight_decay must be >= 0, got {self.weight_decay}.")
        if self.max_epochs < 1:
            raise ConfigError(f"max_epochs must be at least 1, got {self.max_epochs}.")
        if self.patience < 1:
            raise ConfigError(f"patience must be at least 1 epoch, got {self.patience}.")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(
                f"val_fraction must be strictly between 0 and 1 (the paper uses 0.2), got {self.val_fraction}."
            )
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be at least 1, got {self.batch_size}.")
