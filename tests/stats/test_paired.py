"""Paired intervals and three-valued verdicts on synthetic seeds with a known true difference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import VlasteerError
from vlasteer.stats.paired import SMALL_N
from vlasteer.stats.paired import PairedDiff
from vlasteer.stats.paired import align_seeds
from vlasteer.stats.paired import paired_difference
from vlasteer.stats.paired import pooled_difference
from vlasteer.stats.paired import student_t_cdf
from vlasteer.stats.paired import student_t_quantile
from vlasteer.stats.paired import verdict

Z975 = 1.959963984540054  # Φ⁻¹(0.975), from tables
Z95 = 1.6448536269514722  # Φ⁻¹(0.95)


def bernoulli_pairs(rng: np.random.Generator, n: int, p_a: float, p_b: float, rho: float = 0.5):
    """Success of n shared seeds under A and B. With probability rho a seed's two episodes share
    one uniform (the seed's difficulty), else they draw independently, so the marginals stay
    Bernoulli(p_a), Bernoulli(p_b) and the true mean difference is exactly p_a − p_b."""
    u = rng.random(n)
    v = np.where(rng.random(n) < rho, u, rng.random(n))
    return (u < p_a).astype(float), (v < p_b).astype(float)


def test_normal_interval_matches_the_textbook_formula() -> None:
    d = np.array([1, 0, 1, 1, -1, 0, 1, 0, 0, 1] * 4, dtype=float)  # n = 40 ≥ SMALL_N
    r = paired_difference(d, np.zeros_like(d))
    half = Z975 * math.sqrt(np.sum((d - d.mean()) ** 2) / (d.size - 1)) / math.sqrt(d.size)
    assert r.method == "normal"
    assert r.sided == "two"
    assert r.n == 40
    assert r.level == 0.95
    assert r.mean == pytest.approx(0.4)
    assert (r.lo, r.hi) == pytest.approx((0.4 - half, 0.4 + half), rel=1e-9)
    one = paired_difference(d, np.zeros_like(d), sided="lower")
    half1 = half * Z95 / Z975
    assert (one.lo, one.hi) == pytest.approx((0.4 - half1, 0.4 + half1), rel=1e-9)


def test_auto_switches_to_the_bootstrap_below_small_n_and_is_seeded() -> None:
    rng = np.random.default_rng(1)
    a, b = bernoulli_pairs(rng, SMALL_N - 1, 0.7, 0.4)
    r = paired_difference(a, b, seed=3)
    assert r.method == "bootstrap"
    assert r == paired_difference(a, b, seed=3)
    assert paired_difference(a, b, method="normal").method == "normal"
    # the bootstrap percentile ends lie inside the range of possible means
    d = a - b
    assert d.min() <= r.lo <= r.mean <= r.hi <= d.max()
    big = np.concatenate([a, a]), np.concatenate([b, b])
    assert paired_difference(*big).method == "normal"


@pytest.mark.parametrize("n", [20, 60])  # bootstrap and normal; power at n = 20 is ≈ 0.998
def test_true_effect_is_held(n: int) -> None:
    rng = np.random.default_rng(10 + n)
    held = [verdict(paired_difference(*bernoulli_pairs(rng, n, 0.85, 0.25), seed=i)) for i in range(100)]
    assert held.count("held") >= 95


@pytest.mark.parametrize("n", [12, 60])
def test_null_effect_is_not_resolved_in_at_least_90_percent_of_draws(n: int) -> None:
    rng = np.random.default_rng(20 + n)
    out = [verdict(paired_difference(*bernoulli_pairs(rng, n, 0.5, 0.5), seed=i)) for i in range(300)]
    assert out.count("not resolved") / len(out) >= 0.90
    # a two-sided 95 % interval errs about equally in both directions
    assert out.count("held") <= 20
    assert out.count("contradicted") <= 20


@pytest.mark.parametrize("n", [20, 60])
def test_reversed_effect_is_contradicted(n: int) -> None:
    rng = np.random.default_rng(30 + n)
    out = [verdict(paired_difference(*bernoulli_pairs(rng, n, 0.25, 0.85), seed=i)) for i in range(100)]
    assert out.count("contradicted") >= 95
    less = [
        verdict(paired_difference(*bernoulli_pairs(rng, n, 0.25, 0.85), seed=i), "less") for i in range(50)
    ]
    assert less.count("held") >= 47


@pytest.mark.parametrize(("n", "method"), [(80, "normal"), (20, "bootstrap")])
def test_intervals_cover_the_true_difference_at_about_the_nominal_rate(n: int, method: str) -> None:
    rng = np.random.default_rng(40 + n)
    truth = 0.6 - 0.45
    draws = 400
    covered = lower_ok = 0
    for i in range(draws):
        a, b = bernoulli_pairs(rng, n, 0.6, 0.45)
        r = paired_difference(a, b, seed=i)
        assert r.method == method
        covered += r.lo <= truth <= r.hi
        lower_ok += paired_difference(a, b, sided="lower", seed=i).lo <= truth
    # nominal 0.95; a binomial(400, 0.95) count has sd ≈ 0.011, and small-n intervals run a bit short
    assert 0.90 <= covered / draws <= 0.985
    assert 0.90 <= lower_ok / draws <= 0.985


def test_at_least_claim_with_margin() -> None:
    """A ≥ B − δ: held when A is truly slightly worse but within δ, contradicted when far worse."""
    rng = np.random.default_rng(5)
    margin = 0.10
    within = [
        verdict(
            paired_difference(*bernoulli_pairs(rng, 400, 0.58, 0.60, rho=0.8), sided="lower"), margin=margin
        )
        for _ in range(40)
    ]
    assert within.count("held") >= 36
    # the same data fail the strict claim "A beats B" (true Δ = −0.02 < 0)
    strict = [verdict(paired_difference(*bernoulli_pairs(rng, 400, 0.58, 0.60, rho=0.8))) for _ in range(40)]
    assert strict.count("held") <= 2
    far = [
        verdict(
            paired_difference(*bernoulli_pairs(rng, 400, 0.30, 0.60, rho=0.8), sided="lower"), margin=margin
        )
        for _ in range(40)
    ]
    assert far.count("contradicted") >= 36


@pytest.mark.parametrize(
    ("lo", "hi", "direction", "margin", "expected"),
    [
        (0.01, 0.2, "greater", 0.0, "held"),
        (-0.01, 0.2, "greater", 0.0, "not resolved"),
        (0.0, 0.2, "greater", 0.0, "not resolved"),  # touching the bound is not clearing it
        (-0.3, -0.01, "greater", 0.0, "contradicted"),
        (-0.04, 0.1, "greater", 0.05, "held"),
        (-0.2, -0.06, "greater", 0.05, "contradicted"),
        (-0.2, -0.01, "less", 0.0, "held"),
        (0.01, 0.2, "less", 0.0, "contradicted"),
        (-0.2, 0.04, "less", 0.05, "held"),
        (math.nan, math.nan, "greater", 0.0, "not resolved"),
    ],
)
def test_verdict_rule(lo: float, hi: float, direction: str, margin: float, expected: str) -> None:
    d = PairedDiff(mean=0.0, lo=lo, hi=hi, n=10, level=0.95, method="normal")
    assert verdict(d, direction, margin) == expected


def test_pooling_pairs_within_each_cell() -> None:
    rng = np.random.default_rng(7)
    cells = {}
    for name, n, base in [("easy", 40, 0.8), ("hard", 25, 0.2)]:
        seed_difficulty = rng.random(n)
        a = ((seed_difficulty < base + 0.15) & (rng.random(n) < 0.95)).astype(float)
        b = (seed_difficulty < base).astype(float)
        cells[name] = (a, b)
    r = pooled_difference(cells)
    diffs = np.concatenate([a - b for a, b in cells.values()])
    assert r.n == 65
    assert r.method == "normal"
    assert r.mean == pytest.approx(diffs.mean())
    half = Z975 * diffs.std(ddof=1) / math.sqrt(diffs.size)
    assert (r.lo, r.hi) == pytest.approx((diffs.mean() - half, diffs.mean() + half))
    # unpaired, the between-seed variance stays in: the same data give a wider interval
    a_all = np.concatenate([a for a, _ in cells.values()])
    b_all = np.concatenate([b for _, b in cells.values()])
    unpaired_half = Z975 * math.sqrt(a_all.var(ddof=1) / a_all.size + b_all.var(ddof=1) / b_all.size)
    assert r.hi - r.lo < 2 * unpaired_half
    assert pooled_difference(list(cells.values())) == r


def test_bad_input_names_the_problem() -> None:
    with pytest.raises(VlasteerError, match="shared seed"):
        paired_difference([1, 0, 1], [1, 0])
    with pytest.raises(VlasteerError, match="at least 2"):
        paired_difference([1.0], [0.0])
    with pytest.raises(VlasteerError, match="non-finite"):
        paired_difference([1.0, math.nan], [0.0, 0.0])
    with pytest.raises(UnknownNameError, match="Did you mean 'two'"):
        paired_difference([1, 0], [0, 0], sided="tw")
    with pytest.raises(ConfigError, match="level"):
        paired_difference([1, 0], [0, 0], sided="lower", level=0.4)
    with pytest.raises(ConfigError, match="margin"):
        verdict(paired_difference([1, 0], [0, 0]), margin=-0.1)
    with pytest.raises(VlasteerError, match="cell 'x'"):
        pooled_difference({"x": ([1, 0], [1])})


def test_text_shows_the_interval() -> None:
    d = PairedDiff(mean=0.12, lo=0.05, hi=0.19, n=60, level=0.95, method="normal")
    assert d.text() == "+0.120 [+0.050, +0.190] (95% two-sided, paired normal, n=60)"
    one = PairedDiff(mean=0.12, lo=0.05, hi=0.19, n=12, level=0.95, method="bootstrap", sided="lower")
    assert one.text(2) == "+0.12 ≥ +0.05 (95% one-sided, paired bootstrap, n=12)"


def test_align_seeds_keeps_only_shared_seeds_in_order() -> None:
    a = {12: 1.0, 10: 0.0, 11: 1.0}
    b = {11: 0.0, 12: 1.0, 13: 1.0}  # seed 10 failed to run under B, 13 under A
    x, y = align_seeds(a, b)
    assert x.tolist() == [1.0, 1.0]  # seeds 11, 12
    assert y.tolist() == [0.0, 1.0]
    with pytest.raises(VlasteerError, match="share no seed"):
        align_seeds({1: 1.0}, {2: 0.0})


def test_student_t_quantiles_match_the_tables_and_the_t_interval_covers_with_few_replicates() -> None:
    """``method="t"`` is for a few replicates (training seeds): its quantiles are the textbook ones, and on
    normal differences from 4 replicates it covers at the nominal rate, where the bootstrap runs short."""
    table = {1: 12.7062, 2: 4.3027, 3: 3.1824, 4: 2.7764, 5: 2.5706, 10: 2.2281, 30: 2.0423}
    for df, t in table.items():
        assert student_t_quantile(0.975, df) == pytest.approx(t, abs=1e-4)
        assert student_t_quantile(0.025, df) == pytest.approx(-t, abs=1e-4)
    assert student_t_quantile(0.95, 3) == pytest.approx(2.3534, abs=1e-4)
    assert student_t_cdf(0.0, 7) == pytest.approx(0.5)
    r = paired_difference([3.0, 1.0, 2.0], [0.0, 0.0, 0.0], method="t")
    assert (r.method, r.mean) == ("t", 2.0)
    assert r.hi - r.mean == pytest.approx(4.3027 * 1.0 / math.sqrt(3), abs=1e-4)

    rng = np.random.default_rng(7)
    draws = 2000
    t_cover = boot_cover = 0
    for i in range(draws):
        d = rng.normal(1.0, 2.0, 4)
        t = paired_difference(d, np.zeros(4), method="t")
        boot = paired_difference(d, np.zeros(4), method="bootstrap", seed=i)
        t_cover += t.lo <= 1.0 <= t.hi
        boot_cover += boot.lo <= 1.0 <= boot.hi
    assert 0.93 <= t_cover / draws <= 0.97
    assert boot_cover / draws < 0.85
    with pytest.raises(VlasteerError, match="degree of freedom"):
        student_t_cdf(1.0, 0)
