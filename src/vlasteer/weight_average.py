"""An exponential moving average of a model's trainable tensors (Polyak averaging), for ``fit``.

The LFP's training loop keeps a shadow copy of every trainable tensor and, after each optimiser step,
moves it a share ``1 - d`` of the way to the new weights. At the end of training the model takes the
shadow's values. With a constant learning rate the weights keep jumping around the minimum the loss has
reached; their average sits nearer its centre, without the smaller steps a decaying schedule takes
(docs/lfp.md, "Weight averaging").

The decay of update t (1-based) is ``min(decay, (1 + t) / (10 + t))``, TensorFlow's
``ExponentialMovingAverage(num_updates=...)`` rule, so the first steps' random weights leave the
average quickly. The shadow is saved beside each checkpoint, so a resumed run ends with the same average
as one that was never stopped.

Hand-written rather than ``torch.optim.swa_utils.AveragedModel`` because that wraps a whole
``nn.Module`` (a deep copy of the model), and ``fit`` trains backends through their trainable tensors
only (LoRA weights for Qwen3-VL); the arithmetic is a few lines.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vlasteer.errors import VlasteerError

FILE = "weight_average.pt"
"""The shadow's file inside a checkpoint's step directory."""


def decay_at(decay: float, update: int) -> float:
    """The decay of the ``update``-th average (1-based): ``decay``, lowered for the first updates."""
    return min(decay, (1.0 + update) / (10.0 + update))


class WeightAverage:
    """The moving average of ``params``; ``update`` after each optimiser step, ``apply`` at the end."""

    def __init__(self, params: Sequence[Any], decay: float) -> None:
        import torch

        if not 0.0 < decay < 1.0:
            raise VlasteerError(f"a weight average's decay must be in (0, 1), got {decay}")
        self.params = list(params)
        self.decay = decay
        self.updates = 0
        with torch.no_grad():
            self.shadow = [p.detach().clone() for p in self.params]

    def update(self) -> None:
        import torch

        self.updates += 1
        d = decay_at(self.decay, self.updates)
        with torch.no_grad():  # shadow <- d * shadow + (1 - d) * weights
            for s, p in zip(self.shadow, self.params, strict=True):
                s.lerp_(p.detach(), 1.0 - d)

    def apply(self) -> None:
        """Give the model the averaged values."""
        import torch

        with torch.no_grad():
            for p, s in zip(self.params, self.shadow, strict=True):
                p.copy_(s)

    def save(self, directory: Path) -> None:
        import torch

        torch.save({"updates": self.updates, "shadow": [s.cpu() for s in self.shadow]}, directory / FILE)

    def load(self, directory: Path) -> None:
        """Restore the shadow saved in a checkpoint ``directory``; refuse one of another model."""
        import torch

        path = directory / FILE
        if not path.is_file():
            raise VlasteerError(
                f"the checkpoint {directory} holds no weight average, but this run averages its weights; "
                "resume it with the weight_average it was started with, or point the run at a fresh output directory"
            )
        state = torch.load(path, map_location="cpu", weights_only=True)
        shadow = list(state["shadow"])
        if len(shadow) != len(self.params) or any(
            s.shape != p.shape for s, p in zip(shadow, self.params, strict=True)
        ):
            raise VlasteerError(
                f"the weight average in {directory} does not match this model's tensors; "
                "point the run at a fresh output directory"
            )
        self.updates = int(state["updates"])
        self.shadow = [s.to(device=p.device, dtype=p.dtype) for s, p in zip(shadow, self.params, strict=True)]
