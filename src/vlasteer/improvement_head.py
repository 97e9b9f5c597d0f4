"""The ImprovementHead seam: ψ(o_0, task) ≈ Δ̂, regressed on frozen LFP features (Phase 2).

The paper's head (table "improvement predictor hyperparameters"): per-dimension z-scoring of the
frozen π^RFT final hidden state, an MLP d → 64 → 1 with ReLU and dropout 0.1, Adam (lr 1e-3,
weight decay 1e-3), MSE, up to 200 epochs with early stopping on a 20 % validation split. Those
are the defaults of ``ImprovementHeadConfig``. The scaler is fitted on the training split only
(the validation split stays unseen) and is saved with the weights, so a loaded head scores raw
features exactly as the trained one did.

Rows of D_Δ come in contexts: every o_0 of one (task, context) shares that context's Δ̂ and has
near-identical features, so a validation row whose context also sits in training is a twin, not a
test. ``fit(..., groups=contexts)`` therefore splits whole contexts, and ``leave_one_context_out``
scores every context with a head trained without it: the honest estimate of how well ψ ranks a
context it has not seen. ``fit`` without ``groups`` keeps the paper's row split (the shipped head).
"""

from __future__ import annotations

import math
from dataclasses import asdict
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np
import torch
from torch import nn

from vlasteer.errors import VlasteerError
from vlasteer.improvement_head_config import ImprovementHeadConfig

FORMAT = "vlasteer.improvement_head/1"


@runtime_checkable
class ImprovementHead(Protocol):
    def fit(self, features: np.ndarray, delta_hat: np.ndarray) -> HeadFitResult:
        """Regress Δ̂ (N,) on features (N, d)."""
        ...

    def predict(self, features: np.ndarray) -> np.ndarray:
        """ψ (N,) float64 for features (N, d)."""
        ...


@dataclass(frozen=True)
class HeadFitResult:
    """What ``fit`` reports; the validation numbers are on the held-out split at the best epoch.

    The best epoch is chosen on that same split, so ``val_mse`` is slightly optimistic; judge the
    head on D_cal (held out from both) before trusting it.
    """

    val_mse: float
    val_pearson: float
    """Pearson correlation of predicted with observed Δ̂ on the validation split (NaN if either is constant)."""
    train_mse: float
    best_epoch: int
    """1-based epoch whose weights were kept."""
    epochs_run: int
    n_train: int
    n_val: int
    split: str = "row"
    """How the validation split was drawn: "row" (seeded rows, the paper's) or "group" (whole groups)."""

    def to_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


@dataclass(frozen=True)
class ContextValidation:
    """Leave-one-context-out validation: each context predicted by a head trained without it."""

    pearson: float
    """Pearson r of held-out predictions against observed Δ̂ over all rows (NaN if either is constant)."""
    context_pearson: float
    """Pearson r of per-context mean prediction against per-context mean Δ̂ (one point per context;
    NaN below 3 contexts, where two points give ±1 whatever the head does)."""
    mse: float
    """Mean squared error of the held-out predictions over all rows."""
    n_rows: int
    n_contexts: int

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


class _MLP(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, d) -> (N,)
        return self.net(x).squeeze(-1)


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two (N,) arrays; NaN when N < 2 or either is constant."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.size < 2:
        return math.nan
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else math.nan


def _as_features(features: Any, dim: int | None = None) -> np.ndarray:
    x = np.asarray(features, dtype=np.float32)
    if x.ndim != 2:
        raise VlasteerError(f"features must be a 2-D array (N, d), got shape {x.shape}.")
    if dim is not None and x.shape[1] != dim:
        raise VlasteerError(
            f"features have d={x.shape[1]} dimensions but the head was trained on d={dim}; "
            "use features from the same LFP checkpoint the head was fitted on."
        )
    if not np.all(np.isfinite(x)):
        raise VlasteerError("features contain NaN or inf; check the LFP feature extraction.")
    return x


def _validation_split(n: int, c: ImprovementHeadConfig, groups: Any) -> tuple[np.ndarray, np.ndarray, str]:
    """(val rows, train rows, "row" | "group"), seeded by ``c.seed``."""
    rng = np.random.default_rng(c.seed)
    names = [] if groups is None else [str(g) for g in groups]
    if groups is not None and len(names) != n:
        raise VlasteerError(
            f"groups has {len(names)} entries for {n} rows; pass one group (context) per row."
        )
    if len(set(names)) < 2:
        perm = rng.permutation(n)
        n_val = min(n - 1, max(1, round(c.val_fraction * n)))
        return perm[:n_val], perm[n_val:], "row"
    g = np.array(names)
    unique = sorted(set(names))
    target = max(1, round(c.val_fraction * n))
    val_names: list[str] = []
    count = 0
    for k in rng.permutation(len(unique)):
        if count >= target or len(val_names) == len(unique) - 1:
            break
        val_names.append(unique[k])
        count += int(np.sum(g == unique[k]))
    on_val = np.isin(g, val_names)
    return np.flatnonzero(on_val), np.flatnonzero(~on_val), "group"


def leave_one_context_out(
    features: np.ndarray,
    delta_hat: np.ndarray,
    contexts: Any,
    config: ImprovementHeadConfig | None = None,
) -> ContextValidation:
    """Fit one head per context on the other contexts' rows (early stopping on whole contexts),
    predict the held-out context's rows, and correlate all held-out predictions with Δ̂."""
    x = _as_features(features)
    y = np.asarray(delta_hat, dtype=np.float64).reshape(-1)
    ctx = np.array([str(v) for v in contexts])
    if ctx.size != x.shape[0] or y.size != x.shape[0]:
        raise VlasteerError(
            f"features ({x.shape[0]} rows), delta_hat ({y.size}) and contexts ({ctx.size}) must align; "
            "pass one Δ̂ and one context per row."
        )
    names = sorted(set(ctx.tolist()))
    if len(names) < 2:
        raise VlasteerError(
            f"leave-one-context-out needs at least 2 contexts, got {len(names)}; search more contexts."
        )
    pred = np.zeros(y.size)
    for name in names:
        test = ctx == name
        head = MLPImprovementHead(config or ImprovementHeadConfig())
        head.fit(x[~test], y[~test], groups=ctx[~test])
        pred[test] = head.predict(x[test])
    per_pred = [float(pred[ctx == k].mean()) for k in names]
    per_true = [float(y[ctx == k].mean()) for k in names]
    return ContextValidation(
        pearson=pearson(pred, y),
        context_pearson=pearson(np.array(per_pred), np.array(per_true)) if len(names) >= 3 else math.nan,
        mse=float(np.mean((pred - y) ** 2)),
        n_rows=int(y.size),
        n_contexts=len(names),
    )


def _train(
    c: ImprovementHeadConfig, x_tr: torch.Tensor, y_tr: torch.Tensor, x_va: torch.Tensor, y_va: torch.Tensor
) -> tuple[_MLP, float, int, int]:
    """Adam on MSE with early stopping; returns the best-validation model, its MSE, its epoch, epochs run."""
    model = _MLP(x_tr.shape[1], c.hidden, c.dropout)
    opt = torch.optim.Adam(model.parameters(), lr=c.lr, weight_decay=c.weight_decay)
    best_val, best_epoch, best_state, epoch = math.inf, 0, None, 0
    for epoch in range(1, c.max_epochs + 1):
        model.train()
        order = torch.randperm(len(x_tr))
        for start in range(0, len(order), c.batch_size):
            batch = order[start : start + c.batch_size]
            loss = nn.functional.mse_loss(model(x_tr[batch]), y_tr[batch])
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            val = float(nn.functional.mse_loss(model(x_va), y_va))
        if val < best_val:
            best_val, best_epoch = val, epoch
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        elif epoch - best_epoch >= c.patience:
            break
    assert best_state is not None  # the first epoch always improves on +inf
    model.load_state_dict(best_state)
    model.eval()
    return model, best_val, best_epoch, epoch


@dataclass
class MLPImprovementHead:
    """The paper's improvement head. ``fit`` then ``predict``; ``save``/``load`` round-trip exactly."""

    config: ImprovementHeadConfig = field(default_factory=ImprovementHeadConfig)
    _model: _MLP | None = field(default=None, init=False, repr=False)
    _mean: np.ndarray | None = field(default=None, init=False, repr=False)
    _std: np.ndarray | None = field(default=None, init=False, repr=False)
    result: HeadFitResult | None = field(default=None, init=False)

    @property
    def dim(self) -> int | None:
        return None if self._mean is None else int(self._mean.size)

    def fit(self, features: np.ndarray, delta_hat: np.ndarray, groups: Any = None) -> HeadFitResult:
        """Train on features (N, d) and Δ̂ (N,); returns validation MSE and Pearson r.

        ``groups`` (N,), e.g. each row's (task, context): validate on whole groups, so no validation
        row has a training twin. Without it, or with a single group, the split is by row.
        """
        c = self.config
        x = _as_features(features)
        y = np.asarray(delta_hat, dtype=np.float32).reshape(-1)
        if y.size != x.shape[0]:
            raise VlasteerError(
                f"features has {x.shape[0]} rows but delta_hat has {y.size}; pass one Δ̂ per row."
            )
        if not np.all(np.isfinite(y)):
            raise VlasteerError("delta_hat contains NaN or inf; drop those examples from D_Δ.")
        n = x.shape[0]
        if n < 2:
            raise VlasteerError(
                f"the improvement head needs at least 2 examples (one to validate on), got {n}."
            )

        val_idx, train_idx, split = _validation_split(n, c, groups)
        n_val = len(val_idx)

        mean = x[train_idx].mean(axis=0)
        std = x[train_idx].std(axis=0)
        std = np.where(std > 1e-8, std, 1.0).astype(np.float32)  # constant features pass through centred
        self._mean, self._std = mean.astype(np.float32), std

        xt = torch.from_numpy(self._scale(x))
        yt = torch.from_numpy(y)
        # a private RNG stream: seeded weights, dropout and batch order, and the caller's global
        # torch generator is left exactly as it was
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(c.seed)
            model, best_val, best_epoch, epoch = _train(
                c, xt[train_idx], yt[train_idx], xt[val_idx], yt[val_idx]
            )
        x_tr, y_tr, x_va = xt[train_idx], yt[train_idx], xt[val_idx]
        self._model = model
        with torch.no_grad():
            pred_va = model(x_va).numpy()
            train_mse = float(nn.functional.mse_loss(model(x_tr), y_tr))
        self.result = HeadFitResult(
            val_mse=best_val,
            val_pearson=pearson(pred_va, y[val_idx]),
            train_mse=train_mse,
            best_epoch=best_epoch,
            epochs_run=epoch,
            n_train=len(train_idx),
            n_val=n_val,
            split=split,
        )
        return self.result

    def _scale(self, x: np.ndarray) -> np.ndarray:
        assert self._mean is not None
        assert self._std is not None
        return ((x - self._mean) / self._std).astype(np.float32)

    def predict(self, features: np.ndarray) -> np.ndarray:
        """ψ (N,) float64 for raw (unscaled) features (N, d); deterministic (dropout off)."""
        if self._model is None:
            raise VlasteerError(
                "the improvement head is not trained; call fit() or MLPImprovementHead.load(path)."
            )
        x = _as_features(features, self.dim)
        self._model.eval()
        with torch.no_grad():
            return self._model(torch.from_numpy(self._scale(x))).double().numpy()

    def payload(self) -> dict[str, Any]:
        """Weights, scaler, config and fit result as one dict of tensors and plain values."""
        if self._model is None:
            raise VlasteerError("nothing to save: the improvement head is not trained yet.")
        return {
            "format": FORMAT,
            "config": asdict(self.config),
            "dim": self.dim,
            "state_dict": self._model.state_dict(),
            "mean": torch.from_numpy(self._mean),
            "std": torch.from_numpy(self._std),
            "result": None if self.result is None else self.result.to_dict(),
        }

    def save(self, path: str | Path) -> Path:
        """``payload()`` in one torch file (written atomically)."""
        return save_payload(self.payload(), path)

    @classmethod
    def from_payload(cls, payload: dict[str, Any]) -> MLPImprovementHead:
        head = cls(ImprovementHeadConfig(**payload["config"]))
        c = head.config
        model = _MLP(int(payload["dim"]), c.hidden, c.dropout)
        model.load_state_dict(payload["state_dict"])
        model.eval()
        head._model = model
        head._mean = payload["mean"].numpy().astype(np.float32)
        head._std = payload["std"].numpy().astype(np.float32)
        head.result = None if payload["result"] is None else HeadFitResult(**payload["result"])
        return head

    @classmethod
    def load(cls, path: str | Path) -> MLPImprovementHead:
        payload = read_payload(path, (FORMAT,))
        return cls.from_payload(payload)


def save_payload(payload: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_payload(path: str | Path, formats: tuple[str, ...]) -> dict[str, Any]:
    """A saved head's dict, checked to be one of ``formats``; a clear error for a missing or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise VlasteerError(f"no improvement head at {path}; run `vlasteer fit-head` first.")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated or foreign file; the message says which
        raise VlasteerError(f"{path} is not a readable improvement head ({err}); refit it.") from None
    if not isinstance(payload, dict) or payload.get("format") not in formats:
        raise VlasteerError(
            f"{path} is not a vlasteer improvement head (expected format {' or '.join(map(repr, formats))}); "
            "refit it."
        )
    return payload
