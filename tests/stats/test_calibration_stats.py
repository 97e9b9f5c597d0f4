"""Grouped E4 statistics on synthetic calibration runs whose scores cluster by combination."""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest

from vlasteer.errors import VlasteerError
from vlasteer.stats.calibration import gate_statistics
from vlasteer.stats.calibration import group_splits
from vlasteer.stats.calibration import grouped_alpha_sweep
from vlasteer.stats.calibration import harmful_count
from vlasteer.stats.calibration import leave_one_condition_out
from vlasteer.stats.calibration import rate_interval
from vlasteer.thresholds import CalibrationWarning
from vlasteer.thresholds import conformal_threshold

Z95 = 1.6448536269514722  # Φ⁻¹(0.95)


def synthetic_run(seed: int, *, conditions=("c0", "c1", "c2", "c3"), n_pert=10, n_task=5, rows=5, shift=None):
    """Rows of D_cal ∪ evaluation: per combination one Δ̂ (its label) and one ψ, which every row
    of the combination repeats up to a little per-seed jitter. The head sees the true improvement
    z through noise; ``shift`` = (condition, s) adds s to the scores of that condition's harmful
    combinations (a condition where the head is overconfident)."""
    rng = np.random.default_rng(seed)
    scores, deltas, groups, conds = [], [], [], []
    for cond, p, t in itertools.product(conditions, range(n_pert), range(n_task)):
        z = rng.normal()
        harmful = z < -0.3
        psi = z + rng.normal(0.0, 0.7)
        if shift is not None and cond == shift[0] and harmful:
            psi += shift[1]
        for _ in range(rows):
            scores.append(psi + rng.normal(0.0, 0.01))
            deltas.append(-0.4 if harmful else 0.2)
            groups.append(f"{cond}/p{p}/t{t}")
            conds.append(cond)
    return np.array(scores), np.array(deltas), np.array(groups), np.array(conds)


def old_row_split_fprs(scores, deltas, groups, alpha, n_splits=5, seed=0):
    """Test FPR per split of the E4 sweep before issue 15, which split the rows of every
    combination between both sides."""
    rng = np.random.default_rng(seed)
    fprs = []
    for _ in range(n_splits):
        cal, test = [], []
        for g in np.unique(groups):
            idx = rng.permutation(np.flatnonzero(groups == g))
            cal += idx[: idx.size // 2].tolist()
            test += idx[idx.size // 2 :].tolist()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CalibrationWarning)
            q = conformal_threshold(scores[cal], deltas[cal], alpha).q_hat
        harmful = deltas[test] < 0
        fprs.append(float(np.mean(scores[test][harmful] >= q)))
    return fprs


def test_group_splits_never_put_one_combination_on_both_sides() -> None:
    _scores, deltas, groups, _ = synthetic_run(0)
    splits = group_splits(groups, deltas, n_splits=5, seed=3)
    assert len(splits) == 5
    harmful = set(groups[deltas < 0].tolist())
    for cal, test in splits:
        assert set(groups[cal].tolist()).isdisjoint(groups[test].tolist())
        assert sorted(np.concatenate([cal, test]).tolist()) == list(range(groups.size))
        assert harmful & set(groups[cal].tolist())
        assert harmful & set(groups[test].tolist())
    assert not np.array_equal(splits[0][0], splits[1][0])
    assert all(
        np.array_equal(a[0], b[0]) for a, b in zip(splits, group_splits(groups, deltas, seed=3), strict=True)
    )


@pytest.mark.parametrize("seed", range(4))
def test_grouped_sweep_keeps_fpr_within_a_binomial_margin_of_alpha(seed: int) -> None:
    scores, deltas, groups, _ = synthetic_run(seed)
    m_harmful_groups = len(set(groups[deltas < 0].tolist()))
    rows = grouped_alpha_sweep(scores, deltas, groups, n_splits=5, seed=seed)
    assert [r.alpha for r in rows] == [0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40]
    for r in rows:
        # about half the harmful combinations on each side
        m_side = m_harmful_groups / 2
        assert r.m_test_groups == pytest.approx(m_side, rel=0.1)
        margin = Z95 * math.sqrt(r.alpha * (1 - r.alpha) * (1 / m_side + 1 / (m_side + 1)))
        assert r.fpr_margin == pytest.approx(margin, rel=0.15)
        assert r.fpr_mean <= r.alpha + margin
        assert r.fpr_mean >= r.alpha - margin  # it tracks α, not merely refuses everything
        assert r.fpr_min <= r.fpr_mean <= r.fpr_max
        assert r.fpr_sd > 0
        assert r.within_margin
        assert r.never_steers == 0


def test_row_split_sweep_understates_the_spread_that_grouped_splits_show() -> None:
    scores, deltas, groups, _ = synthetic_run(2)
    old = old_row_split_fprs(scores, deltas, groups, 0.1)
    grouped = grouped_alpha_sweep(scores, deltas, groups, [0.1])[0]
    # every harmful test row has a near-identical twin in calibration, so the old FPR sits on α
    assert abs(np.mean(old) - 0.1) < 0.02
    assert grouped.fpr_sd > 5 * np.std(old, ddof=1)


def test_leave_one_condition_out_exposes_a_shift_the_row_split_sweep_hides() -> None:
    scores, deltas, groups, conds = synthetic_run(11, shift=("c3", 1.0))
    alpha = 0.1
    # The old sweep looks fine: every harmful test row has a twin on the calibration side.
    old = float(np.mean(old_row_split_fprs(scores, deltas, groups, alpha)))
    m_side = len(set(groups[deltas < 0].tolist())) / 2
    assert old <= alpha + Z95 * math.sqrt(alpha * (1 - alpha) * (2 / m_side))
    # Held out, condition c3's harmful combinations pass a threshold set on the other conditions.
    loco = {h.condition: h for h in leave_one_condition_out(scores, deltas, conds, alpha, groups=groups)}
    assert sorted(loco) == ["c0", "c1", "c2", "c3"]
    held = loco["c3"]
    in_c3 = conds == "c3"
    assert held.m_test == int(np.sum(deltas[in_c3] < 0))
    assert held.m_test_groups == len(set(groups[in_c3 & (deltas < 0)].tolist()))
    # independently: the unshifted conditions' 90 % harmful quantile lies far below c3's shifted scores
    q_other = np.quantile(scores[~in_c3 & (deltas < 0)], 0.9)
    expected = float(np.mean(scores[in_c3 & (deltas < 0)] >= q_other))
    assert expected > 0.4
    assert held.fpr == pytest.approx(expected, abs=0.05)
    assert held.exceeds
    assert not any(loco[c].exceeds for c in ("c0", "c1", "c2"))


def test_leave_one_condition_out_without_a_shift_stays_near_alpha() -> None:
    scores, deltas, groups, conds = synthetic_run(12)
    out = leave_one_condition_out(scores, deltas, conds, 0.2, groups=groups)
    assert sum(h.exceeds for h in out) <= 1
    assert np.mean([h.fpr for h in out]) == pytest.approx(0.2, abs=0.1)


def test_effective_m_counts_combinations_not_rows() -> None:
    # the shipped demo's shape: 42 combinations × 5 rows, 15 of them harmful
    groups = np.repeat([f"g{i}" for i in range(42)], 5)
    deltas = np.where(np.repeat(np.arange(42) < 15, 5), -0.2, 0.0)
    h = harmful_count(deltas, groups)
    assert (h.m, h.m_eff, h.n, h.n_groups) == (75, 15, 210, 42)


def test_wilson_interval_matches_scipy() -> None:
    stats = pytest.importorskip("scipy.stats")
    for k, n in [(2, 15), (0, 15), (15, 15), (30, 75)]:
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert rate_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)
    assert all(math.isnan(v) for v in rate_interval(0, 0))


def test_gate_statistics_count_combinations_for_the_intervals() -> None:
    scores, deltas, groups, _ = synthetic_run(3)
    q = 0.5
    g = gate_statistics(scores, deltas, q, groups)
    harmful = deltas < 0
    assert g.confusion.fp == int(np.sum(harmful & (scores >= q)))
    assert g.confusion.tn == int(np.sum(harmful & (scores < q)))
    m_eff = len(set(groups[harmful].tolist()))
    n_help = len(set(groups[~harmful].tolist()))
    assert (g.harmful.m, g.harmful.m_eff, g.n_helpful_groups) == (int(harmful.sum()), m_eff, n_help)
    assert (g.fpr_lo, g.fpr_hi) == pytest.approx(rate_interval(g.confusion.fpr * m_eff, m_eff))
    # an interval at the row count would be √5 narrower: rows of one combination are not independent
    rows_lo, rows_hi = rate_interval(g.confusion.fp, g.confusion.n_harmful)
    assert g.fpr_hi - g.fpr_lo > 2 * (rows_hi - rows_lo)
    assert g.to_dict()["m_eff"] == m_eff


def test_bad_input_names_the_problem() -> None:
    with pytest.raises(VlasteerError, match="one group per row"):
        grouped_alpha_sweep([0.1, 0.2, 0.3], [0.0, -1.0, 1.0], ["a", "b"])
    with pytest.raises(VlasteerError, match="at least 2 conditions"):
        leave_one_condition_out([0.1, 0.2], [0.0, -1.0], ["a", "a"])
    with pytest.raises(VlasteerError, match="at least 2 combinations"):
        group_splits(["a", "a"], [0.0, -1.0])
    with pytest.raises(VlasteerError, match="finite"):
        harmful_count([math.nan, 0.0], ["a", "b"])
