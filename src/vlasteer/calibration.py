"""The Calibrator seam: conformal refusal for the improvement head (the paper's Phase 3).

The improvement head scores an initial state, s = ψ(o_0, task). On a held-out calibration set
with Monte Carlo improvements Δ̂, label Y = 1{Δ̂ ≥ 0} (Y = 0: steering was harmful). The paper's
class-conditional conformal rule (appendix "Conformal Guarantee for Calibrated Refusal"):

    sort the m harmful scores s⁰_(1) ≤ … ≤ s⁰_(m);  k = ⌈(m + 1)(1 − α)⌉;
    q̂ = s⁰_(k), or q̂ = +∞ if k > m;           steer iff ψ ≥ q̂.

Under exchangeability (and continuous scores) P(ψ(X) ≥ q̂ | Y = 0) ≤ α, marginally over the
calibration draw. Beyond the paper, the calibrator also offers

* ``method="pac"``: the smallest order statistic whose FPR is ≤ α with probability ≥ 1 − δ over
  the calibration draw (an exact binomial / Clopper–Pearson bound on the order statistic, i.e. a
  training-conditional guarantee), and
* Mondrian (per-task) calibration: one threshold per group, with a documented fallback for groups
  with too few harmful examples or never seen in calibration.

This module holds the seam (``Calibrator``, ``ConformalCalibrator``); the one steering gate,
``ImprovementGate`` (ψ from the LFP's features at o_0, then the threshold: NR, RFT and CP differ only
in the threshold), which ``language_sources.Steered``, the deployment's ``deploy.steering`` wrappers
and the proxy call; and the paper's confusion-matrix metrics (``Confusion``, ``confusion``). The
thresholds themselves and their JSON are in ``thresholds.py``, the exact order-statistic arithmetic
behind k in ``conformal_ranks.py``; E4's α sweep is ``stats.calibration.grouped_alpha_sweep``.
Everything here is pure numpy; see ``docs/calibration.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.thresholds import AnyThreshold
from vlasteer.thresholds import MondrianThreshold
from vlasteer.thresholds import Threshold
from vlasteer.thresholds import _as_scores
from vlasteer.thresholds import conformal_threshold
from vlasteer.thresholds import mondrian_threshold

# --------------------------------------------------------------------------------------------
# The Calibrator seam
# --------------------------------------------------------------------------------------------


@runtime_checkable
class Calibrator(Protocol):
    def fit(
        self, scores: Any, delta_hat: Any, alpha: float | None = None, groups: Any = None
    ) -> AnyThreshold:
        """Calibrate a threshold from scores ψ (N,) and improvements Δ̂ (N,)."""
        ...


class CalibrationRule(Protocol):
    """What a calibrator reads of its configuration (``phases.schema.CalibrateConfig`` is one): the seam
    names the fields rather than importing the pipeline's schema, so the dependency points one way."""

    alpha: float
    method: str
    delta: float
    per_task: bool
    fallback: str


@dataclass(frozen=True)
class ConformalCalibrator:
    """The calibrator of the paper, with the PAC and per-task (Mondrian) options of the run's ``calibrate``.

    ``config`` is a ``phases.schema.CalibrateConfig`` (its ``alpha``, ``method``, ``delta``, ``per_task`` and
    ``fallback``; the held-out combinations and N_cal are the stage's). ``vlasteer calibrate`` fits through it.
    """

    config: CalibrationRule

    def fit(
        self, scores: Any, delta_hat: Any, alpha: float | None = None, groups: Any = None
    ) -> AnyThreshold:
        c = self.config
        a = c.alpha if alpha is None else alpha
        if c.per_task:
            if groups is None:
                raise ConfigError("per_task calibration needs groups=[task of each calibration example].")
            return mondrian_threshold(
                scores, delta_hat, groups, a, method=c.method, delta=c.delta, fallback=c.fallback
            )
        return conformal_threshold(scores, delta_hat, a, method=c.method, delta=c.delta)


# --------------------------------------------------------------------------------------------
# The gate: ψ from the LFP's features, then the threshold
# --------------------------------------------------------------------------------------------


class _Scorer(Protocol):
    def predict(self, features: np.ndarray) -> np.ndarray: ...


@dataclass
class ImprovementGate:
    """``gate(observations_0, tasks) -> [steer?]``: ψ = head(features(o_0, task)), then ψ ≥ q̂.

    This is the callable that ``language_sources.Steered`` takes (``deploy.steering.make_gate`` builds
    it for a variant; ``language_sources.read_gate`` reads its decisions with ψ). ``features`` is the LFP's
    ``features`` method ((B, d) final hidden states), ``head`` any object with ``predict`` (the
    ``ImprovementHead`` seam), and ``threshold`` a ``Threshold`` (NR, RFT or CP) or a
    ``MondrianThreshold``. For a per-task threshold, ``group_of`` maps the prompt text the gate
    receives to its task name (default: the text itself). ``last_scores`` keeps the most recent ψ
    so the caller can log it beside each decision.
    """

    features: Callable[[Any, Sequence[str]], np.ndarray]
    head: _Scorer
    threshold: AnyThreshold
    group_of: Callable[[str], str] | None = None
    last_scores: list[float] = field(default_factory=list)

    def __call__(self, observations: Any, tasks: Sequence[str]) -> list[bool]:
        tasks = list(tasks)
        feats = np.asarray(self.features(observations, tasks))
        if feats.ndim != 2 or feats.shape[0] != len(tasks):
            raise VlasteerError(
                f"features returned shape {feats.shape} for {len(tasks)} episodes; expected (B, d)."
            )
        scores = np.asarray(self.head.predict(feats), dtype=np.float64).reshape(-1)
        if scores.size != len(tasks):
            raise VlasteerError(
                f"the improvement head returned {scores.size} scores for {len(tasks)} episodes."
            )
        self.last_scores = [float(v) for v in scores]
        groups = [self.group_of(t) for t in tasks] if self.group_of else tasks
        return [bool(v) for v in self.threshold.steer(scores, groups)]


# --------------------------------------------------------------------------------------------
# Metrics: the paper's confusion matrix (E4's α sweep is stats.calibration's)
# --------------------------------------------------------------------------------------------


def _rate(num: int, den: int) -> float:
    return num / den if den else math.nan


@dataclass(frozen=True)
class Confusion:
    """Steering decisions against Y = 1{Δ̂ ≥ 0}, with the paper's definitions (Table "confusion").

    Positive = steering helpful (Y = 1). TPR = helpful & steers / helpful; FPR = harmful & steers /
    harmful; TNR = harmful & refuses / harmful; FNR = helpful & refuses / helpful; accuracy =
    (TP + TN) / N; refusal rate = refusals / N. A rate with an empty denominator is NaN.
    """

    tp: int
    fp: int
    tn: int
    fn: int

    @property
    def n(self) -> int:
        return self.tp + self.fp + self.tn + self.fn

    @property
    def n_helpful(self) -> int:
        return self.tp + self.fn

    @property
    def n_harmful(self) -> int:
        return self.fp + self.tn

    @property
    def tpr(self) -> float:
        return _rate(self.tp, self.n_helpful)

    @property
    def fpr(self) -> float:
        return _rate(self.fp, self.n_harmful)

    @property
    def tnr(self) -> float:
        return _rate(self.tn, self.n_harmful)

    @property
    def fnr(self) -> float:
        return _rate(self.fn, self.n_helpful)

    @property
    def accuracy(self) -> float:
        return _rate(self.tp + self.tn, self.n)

    @property
    def refusal_rate(self) -> float:
        return _rate(self.tn + self.fn, self.n)

    def to_dict(self) -> dict[str, float]:
        keys = ("tp", "fp", "tn", "fn", "n", "n_helpful", "n_harmful")
        rates = ("accuracy", "tpr", "fpr", "tnr", "fnr", "refusal_rate")
        return {k: getattr(self, k) for k in keys + rates}


def confusion(scores: Any, delta_hat: Any, threshold: float | AnyThreshold, groups: Any = None) -> Confusion:
    """The confusion matrix of steering decisions ψ ≥ q̂ (per group for a Mondrian threshold)."""
    s = _as_scores("scores", scores)
    d = _as_scores("delta_hat", delta_hat)
    if s.shape != d.shape:
        raise VlasteerError(f"scores has {s.size} entries but delta_hat has {d.size}; pass one Δ̂ per score.")
    if isinstance(threshold, (Threshold, MondrianThreshold)):
        steer = threshold.steer(s, groups)
    else:
        steer = s >= float(threshold)
    helpful = d >= 0
    return Confusion(
        tp=int(np.sum(steer & helpful)),
        fp=int(np.sum(steer & ~helpful)),
        tn=int(np.sum(~steer & ~helpful)),
        fn=int(np.sum(~steer & helpful)),
    )
