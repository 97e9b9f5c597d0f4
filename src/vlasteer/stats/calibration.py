"""Grouped statistics of the conformal gate (experiment E4): who the calibration guarantee covers.

The rows of one calibration combination (task, condition, perturbation) share a label, because
Δ̂ is measured per combination, and have near-identical scores ψ(o_0). They are one example
repeated, not independent ones, so every statistic here treats the combination as the unit:

* ``group_splits``: random calibration/test splits that put each combination's rows wholly on
  one side (stratified by whether the combination is harmful, so both sides get some);
* ``grouped_alpha_sweep``: target α against empirical test FPR over those splits, with the
  spread over splits and a binomial margin computed from the number of harmful *combinations*;
* ``leave_one_condition_out``: calibrate on every other condition, test on the held-out one:
  transfer to a condition the calibration never saw, which is the deployment question;
* ``harmful_count``: m (harmful rows) beside the effective m (distinct harmful combinations);
* ``gate_statistics``: a gate's confusion matrix on a test set, with Wilson intervals for its FPR
  and TPR whose sample sizes are the harmful / helpful *combinations*.

Labels follow ``vlasteer.calibration``: Y = 1{Δ̂ ≥ 0}, so Δ̂ = 0 counts as helpful everywhere.
Thresholds come from ``vlasteer.thresholds.conformal_threshold`` and decisions from
``vlasteer.calibration.confusion``; nothing here re-derives the conformal quantile.

The binomial margin of a test FPR at target α (``fpr_margin``) is the one-sided z-bound
z_level · √(α(1 − α)(1/m_test + 1/(m_cal + 1))), with m_test and m_cal counted in harmful
combinations: the first term is the test draw's sampling error, the second the calibration draw's
(the conformal FPR over calibration draws has variance ≈ α(1 − α)/(m_cal + 2)). An FPR above
α + margin is more than a correct gate should show on that many combinations.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from vlasteer.calibration import Confusion
from vlasteer.calibration import confusion
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.thresholds import CalibrationWarning
from vlasteer.thresholds import conformal_threshold

ALPHAS = (0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40)


def _arrays(scores: Any, delta_hat: Any, groups: Any, name: str = "groups") -> tuple[np.ndarray, ...]:
    s = np.asarray(scores, dtype=np.float64)
    d = np.asarray(delta_hat, dtype=np.float64)
    if s.ndim != 1 or d.shape != s.shape:
        raise VlasteerError(
            f"scores {s.shape} and delta_hat {d.shape} must be 1-D and the same length; "
            "pass one ψ and one Δ̂ per calibration row."
        )
    if not (np.isfinite(s).all() and np.isfinite(d).all()):
        raise VlasteerError("scores and delta_hat must be finite; drop rows whose Δ̂ could not be measured.")
    if isinstance(groups, str):
        raise VlasteerError(f"{name} must be one label per row, not the single string {groups!r}.")
    g = np.array([str(x) for x in groups])
    if g.shape != s.shape:
        raise VlasteerError(
            f"{name} has {g.size} entries but there are {s.size} rows; pass one {name[:-1]} per row "
            "(e.g. 'condition/perturbation/task')."
        )
    return s, d, g


def fpr_margin(alpha: float, m_test: float, m_cal: float, level: float = 0.95) -> float:
    """One-sided binomial margin of a test FPR at α; m_test, m_cal: harmful combinations."""
    if m_test <= 0:
        return math.nan
    z = NormalDist().inv_cdf(level)
    return z * math.sqrt(alpha * (1 - alpha) * (1 / m_test + 1 / (m_cal + 1)))


@dataclass(frozen=True)
class HarmfulCount:
    """How many harmful examples a calibration set really has."""

    m: int
    """Harmful rows (Δ̂ < 0)."""
    m_eff: int
    """Distinct combinations with a harmful row: the number of independent harmful examples."""
    n: int
    """All rows."""
    n_groups: int
    """All distinct combinations."""


def harmful_count(delta_hat: Any, groups: Any) -> HarmfulCount:
    """m beside the effective m (distinct harmful combinations) of rows labelled by ``groups``."""
    _, d, g = _arrays(np.zeros(len(np.asarray(delta_hat))), delta_hat, groups)
    harmful = d < 0
    return HarmfulCount(
        m=int(harmful.sum()),
        m_eff=len(set(g[harmful].tolist())),
        n=int(d.size),
        n_groups=len(set(g.tolist())),
    )


def rate_interval(k: float, n: float, level: float = 0.95) -> tuple[float, float]:
    """Two-sided Wilson interval of a proportion k/n; (NaN, NaN) when n = 0.

    ``k`` may be fractional: a rate measured on rows, times the effective n (combinations).
    """
    if n <= 0:
        return math.nan, math.nan
    z = NormalDist().inv_cdf((1 + level) / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class GateStatistics:
    """A gate's decisions on a test set, with intervals at the effective sample sizes."""

    confusion: Confusion
    """Row counts and the paper's rates (accuracy, TPR, FPR, TNR, FNR, refusal rate)."""
    harmful: HarmfulCount
    n_helpful_groups: int
    """Distinct combinations with a helpful row (Δ̂ ≥ 0): the effective n behind TPR."""
    fpr_lo: float
    fpr_hi: float
    tpr_lo: float
    tpr_hi: float
    level: float

    def to_dict(self) -> dict[str, Any]:
        return {
            **self.confusion.to_dict(),
            "m": self.harmful.m,
            "m_eff": self.harmful.m_eff,
            "n_groups": self.harmful.n_groups,
            "n_helpful_groups": self.n_helpful_groups,
            "fpr_interval": [self.fpr_lo, self.fpr_hi],
            "tpr_interval": [self.tpr_lo, self.tpr_hi],
            "level": self.level,
        }


def gate_statistics(
    scores: Any,
    delta_hat: Any,
    threshold: Any,
    groups: Any,
    *,
    level: float = 0.95,
    threshold_groups: Any = None,
) -> GateStatistics:
    """``confusion`` of ``threshold`` (a float, ``Threshold`` or ``MondrianThreshold``) on the rows,
    with Wilson intervals for FPR over m_eff harmful and TPR over the helpful combinations.

    ``groups``: each row's combination; ``threshold_groups``: the per-task groups a Mondrian
    threshold steers by (its ``steer(scores, groups)`` argument).
    """
    s, d, g = _arrays(scores, delta_hat, groups)
    c = confusion(s, d, threshold, threshold_groups)
    h = harmful_count(d, g)
    n_help = len(set(g[d >= 0].tolist()))
    fpr = rate_interval(c.fpr * h.m_eff, h.m_eff, level) if c.n_harmful else (math.nan, math.nan)
    tpr = rate_interval(c.tpr * n_help, n_help, level) if c.n_helpful else (math.nan, math.nan)
    return GateStatistics(
        confusion=c,
        harmful=h,
        n_helpful_groups=n_help,
        fpr_lo=fpr[0],
        fpr_hi=fpr[1],
        tpr_lo=tpr[0],
        tpr_hi=tpr[1],
        level=float(level),
    )


def group_splits(
    groups: Any, delta_hat: Any, *, n_splits: int = 5, cal_fraction: float = 0.5, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n_splits`` seeded (cal rows, test rows) index pairs; no group has rows on both sides.

    Groups are drawn separately among harmful ones (any row with Δ̂ < 0) and the rest, a share
    ``cal_fraction`` of each (at least one on each side when a class has two or more groups).
    """
    if not 0.0 < cal_fraction < 1.0:
        raise ConfigError(f"cal_fraction must be strictly between 0 and 1, got {cal_fraction}.")
    if n_splits < 1:
        raise ConfigError(f"n_splits must be at least 1, got {n_splits}.")
    _, d, g = _arrays(np.zeros(len(np.asarray(delta_hat))), delta_hat, groups)
    names = sorted(set(g.tolist()))
    if len(names) < 2:
        raise VlasteerError(
            f"a grouped split needs at least 2 combinations, got {len(names)}; calibrate on more combinations."
        )
    harmful_names = set(g[d < 0].tolist())
    classes = [[x for x in names if x in harmful_names], [x for x in names if x not in harmful_names]]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_splits):
        cal_names: list[str] = []
        for members in classes:
            perm = [members[i] for i in rng.permutation(len(members))]
            k = round(cal_fraction * len(perm))
            if len(perm) >= 2:
                k = min(len(perm) - 1, max(1, k))
            cal_names += perm[:k]
        on_cal = np.isin(g, cal_names)
        out.append((np.flatnonzero(on_cal), np.flatnonzero(~on_cal)))
    return out


def _threshold(s: np.ndarray, d: np.ndarray, alpha: float, method: str, delta: float):
    with warnings.catch_warnings():
        # a calibration part too small to steer is counted in never_steers, not warned per split
        warnings.simplefilter("ignore", CalibrationWarning)
        return conformal_threshold(s, d, alpha, method=method, delta=delta)


@dataclass(frozen=True)
class GroupedSweepRow:
    """One α of the grouped E4 sweep, over ``n_splits`` combination-wise splits."""

    alpha: float
    fpr_mean: float
    """Test FPR (over rows), averaged over splits with a harmful test row."""
    fpr_sd: float
    """Spread of the test FPR over those splits (sample sd; NaN with fewer than 2)."""
    fpr_min: float
    fpr_max: float
    fpr_margin: float
    """Binomial margin of one split's FPR (module docstring), from the mean harmful combinations
    per side; the mean over splits varies less, so the margin is conservative for ``fpr_mean``."""
    tpr_mean: float
    refusal_mean: float
    m_test_groups: float
    """Harmful combinations on the test side, averaged over splits."""
    m_cal_groups: float
    """Harmful combinations on the calibration side, averaged over splits."""
    n_splits: int
    never_steers: int
    """Splits whose calibration side had too few harmful rows (q̂ = +inf)."""

    @property
    def within_margin(self) -> bool:
        """FPR mean ≤ α + margin (False when there was no harmful test row)."""
        return bool(self.fpr_mean <= self.alpha + self.fpr_margin)


def _harmful_groups(g: np.ndarray, d: np.ndarray) -> int:
    return len(set(g[d < 0].tolist()))


def grouped_alpha_sweep(
    scores: Any,
    delta_hat: Any,
    groups: Any,
    alphas: Sequence[float] = ALPHAS,
    *,
    n_splits: int = 5,
    cal_fraction: float = 0.5,
    seed: int = 0,
    method: str = "conformal",
    delta: float = 0.1,
    level: float = 0.95,
) -> list[GroupedSweepRow]:
    """Target α against test FPR over combination-wise splits (``group_splits``).

    ``groups`` (N,): the combination of each row, e.g. "condition/perturbation/task"; rows of one
    combination from D_cal and from evaluation belong together.
    """
    s, d, g = _arrays(scores, delta_hat, groups)
    splits = group_splits(g, d, n_splits=n_splits, cal_fraction=cal_fraction, seed=seed)
    m_test = float(np.mean([_harmful_groups(g[t], d[t]) for _, t in splits]))
    m_cal = float(np.mean([_harmful_groups(g[c], d[c]) for c, _ in splits]))
    rows = []
    for alpha in alphas:
        fprs, tprs, refusals, never = [], [], [], 0
        for cal, test in splits:
            t = _threshold(s[cal], d[cal], alpha, method, delta)
            never += int(t.never_steers)
            c = confusion(s[test], d[test], t)
            if c.n_harmful:
                fprs.append(c.fpr)
            if c.n_helpful:
                tprs.append(c.tpr)
            refusals.append(c.refusal_rate)
        rows.append(
            GroupedSweepRow(
                alpha=float(alpha),
                fpr_mean=float(np.mean(fprs)) if fprs else math.nan,
                fpr_sd=float(np.std(fprs, ddof=1)) if len(fprs) > 1 else math.nan,
                fpr_min=float(np.min(fprs)) if fprs else math.nan,
                fpr_max=float(np.max(fprs)) if fprs else math.nan,
                fpr_margin=fpr_margin(float(alpha), m_test, m_cal, level),
                tpr_mean=float(np.mean(tprs)) if tprs else math.nan,
                refusal_mean=float(np.mean(refusals)),
                m_test_groups=m_test,
                m_cal_groups=m_cal,
                n_splits=len(splits),
                never_steers=never,
            )
        )
    return rows


@dataclass(frozen=True)
class HeldOutCondition:
    """The gate calibrated without one condition, tested on that condition's rows."""

    condition: str
    alpha: float
    q_hat: float
    """Threshold from the other conditions' rows; +inf when they cannot support steering."""
    fpr: float
    """Test FPR on the held-out condition (NaN without a harmful row there)."""
    fpr_margin: float
    tpr: float
    refusal_rate: float
    m_test: int
    """Harmful rows of the held-out condition."""
    m_test_groups: int
    """Harmful combinations of the held-out condition."""
    m_cal_groups: int
    """Harmful combinations the threshold was calibrated on."""
    n_test: int

    @property
    def exceeds(self) -> bool:
        """FPR > α + margin: the guarantee did not transfer to this condition."""
        return bool(self.fpr > self.alpha + self.fpr_margin)


def leave_one_condition_out(
    scores: Any,
    delta_hat: Any,
    conditions: Any,
    alpha: float = 0.1,
    *,
    groups: Any = None,
    method: str = "conformal",
    delta: float = 0.1,
    level: float = 0.95,
) -> list[HeldOutCondition]:
    """For each condition: calibrate on the others' rows at ``alpha``, test on its rows.

    ``conditions`` (N,): each row's condition. ``groups`` (N,): each row's combination, for the
    harmful-combination counts of the margin; without it every row counts as its own combination.
    """
    s, d, cond = _arrays(scores, delta_hat, conditions, "conditions")
    g = np.arange(s.size).astype(str) if groups is None else _arrays(s, d, groups)[2]
    names = sorted(set(cond.tolist()))
    if len(names) < 2:
        raise VlasteerError(
            f"leave-one-condition-out needs rows from at least 2 conditions, got {names}; "
            "calibrate or evaluate on more conditions."
        )
    out = []
    for name in names:
        test = cond == name
        t = _threshold(s[~test], d[~test], alpha, method, delta)
        c = confusion(s[test], d[test], t)
        m_t = _harmful_groups(g[test], d[test])
        m_c = _harmful_groups(g[~test], d[~test])
        out.append(
            HeldOutCondition(
                condition=name,
                alpha=float(alpha),
                q_hat=float(t.q_hat),
                fpr=c.fpr,
                fpr_margin=fpr_margin(float(alpha), m_t, m_c, level),
                tpr=c.tpr,
                refusal_rate=c.refusal_rate,
                m_test=c.n_harmful,
                m_test_groups=m_t,
                m_cal_groups=m_c,
                n_test=c.n,
            )
        )
    return out
