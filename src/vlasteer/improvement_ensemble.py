"""Beyond the paper: an ensemble of improvement heads, scored by a lower bound (``head.ensemble``).

K heads are fitted on the same D_Δ with seeds seed, seed + 1, … (each its own validation split, initial
weights and batch order). ψ(X) = mean_k ψ_k(X) − ``ensemble_spread`` · sd_k ψ_k(X). Where the heads
agree, ψ is their mean; where they disagree, as they do on features unlike any training context (an
unseen lighting, say), ψ falls. The conformal threshold is then calibrated on this ψ exactly as on one
head's, so the guarantee P(steer | harmful) ≤ α is unchanged: only the score differs.

Why: on a development run the single head's seed alone decided whether CP − VLA was held and whether
CP − RFT was contradicted; the ensemble made the outcome stable (docs/lfp.md, "How stable is the gate?",
measured with ``bench/gate_stability.py``).

``load_head`` reads either kind of saved head.
"""

from __future__ import annotations

from dataclasses import asdict
from dataclasses import dataclass
from dataclasses import field
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.errors import VlasteerError
from vlasteer.improvement_head import FORMAT as SINGLE_FORMAT
from vlasteer.improvement_head import HeadFitResult
from vlasteer.improvement_head import MLPImprovementHead
from vlasteer.improvement_head import read_payload
from vlasteer.improvement_head import save_payload
from vlasteer.improvement_head_config import ImprovementHeadConfig

FORMAT = "vlasteer.improvement_head_ensemble/1"


@dataclass
class EnsembleImprovementHead:
    """``config.ensemble`` MLP heads; ``predict`` is their mean minus ``ensemble_spread`` standard deviations."""

    config: ImprovementHeadConfig = field(default_factory=ImprovementHeadConfig)
    members: list[MLPImprovementHead] = field(default_factory=list)
    result: HeadFitResult | None = field(default=None, init=False)

    def member_configs(self) -> list[ImprovementHeadConfig]:
        c = self.config
        return [replace(c, seed=c.seed + k, ensemble=1, ensemble_spread=0.0) for k in range(c.ensemble)]

    def fit(self, features: np.ndarray, delta_hat: np.ndarray, groups: Any = None) -> HeadFitResult:
        """Fit every member; the returned validation numbers are the members' means (epochs: the first's)."""
        self.members = [MLPImprovementHead(mc) for mc in self.member_configs()]
        results = [m.fit(features, delta_hat, groups=groups) for m in self.members]
        first = results[0]
        self.result = replace(
            first,
            val_mse=float(np.mean([r.val_mse for r in results])),
            val_pearson=nanmean([r.val_pearson for r in results]),
            train_mse=float(np.mean([r.train_mse for r in results])),
        )
        return self.result

    def member_predictions(self, features: np.ndarray) -> np.ndarray:
        """(K, N): each member's ψ."""
        if not self.members:
            raise VlasteerError(
                "the improvement head ensemble is not trained; call fit() or load_head(path)."
            )
        return np.stack([m.predict(features) for m in self.members])

    def predict(self, features: np.ndarray) -> np.ndarray:
        """ψ (N,) float64: mean − ensemble_spread · sd over the members (population sd)."""
        p = self.member_predictions(features)
        return p.mean(axis=0) - self.config.ensemble_spread * p.std(axis=0)

    def save(self, path: str | Path) -> Path:
        if not self.members:
            raise VlasteerError("nothing to save: the improvement head ensemble is not trained yet.")
        payload = {
            "format": FORMAT,
            "config": asdict(self.config),
            "members": [m.payload() for m in self.members],
            "result": None if self.result is None else self.result.to_dict(),
        }
        return save_payload(payload, path)

    @classmethod
    def from_payload(cls, payload: dict[str, Any]) -> EnsembleImprovementHead:
        head = cls(ImprovementHeadConfig(**payload["config"]))
        head.members = [MLPImprovementHead.from_payload(p) for p in payload["members"]]
        if len(head.members) != head.config.ensemble:
            raise VlasteerError(
                f"the saved ensemble has {len(head.members)} heads but its config says {head.config.ensemble}; "
                "refit it."
            )
        head.result = None if payload["result"] is None else HeadFitResult(**payload["result"])
        return head


def new_head(config: ImprovementHeadConfig) -> MLPImprovementHead | EnsembleImprovementHead:
    """The paper's single head for ``ensemble`` = 1, an ensemble otherwise."""
    return EnsembleImprovementHead(config) if config.ensemble > 1 else MLPImprovementHead(config)


def load_head(path: str | Path) -> MLPImprovementHead | EnsembleImprovementHead:
    """A head saved by either kind's ``save``."""
    payload = read_payload(path, (SINGLE_FORMAT, FORMAT))
    if payload["format"] == FORMAT:
        return EnsembleImprovementHead.from_payload(payload)
    return MLPImprovementHead.from_payload(payload)


def nanmean(values: list[float]) -> float:
    """The mean of the finite values, NaN when there are none (a member's validation Pearson is NaN when its
    validation targets are constant), without numpy's empty-slice warning."""
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")
