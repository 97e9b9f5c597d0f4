"""Paired differences on shared seeds, their intervals, and the three-valued verdict.

Every comparison of two methods in vlasteer runs both on the same seeds, so the outcome of seed i
under method A and under method B form a pair, and the statistic is the per-seed difference
d_i = a_i − b_i. Pairing removes the seed-to-seed variance the two methods share, which is most of
it when both see the same initial states.

The interval of the mean difference (``paired_difference``):

* ``method="normal"``: mean ± z · sd(d) / √n, with z the standard normal quantile. Used when
  n ≥ ``SMALL_N`` (30) under ``method="auto"``.
* ``method="bootstrap"``: the percentile bootstrap over seeds (resample the n pairs with
  replacement, ``N_BOOT`` times, seeded), used for n < ``SMALL_N`` under ``"auto"``, where the
  normal quantile is not yet trustworthy for bounded, skewed outcomes such as success rates.
  With very few pairs the percentile bootstrap runs narrow (n identical differences give a
  zero-width interval, whatever the truth), so below about 10 pairs no verdict says much; pool
  cells (``pooled_difference``) or run more seeds.

* ``method="t"``: mean ± t · sd(d) / √n, with t Student's quantile on n − 1 degrees of freedom. Never
  picked by ``"auto"``: it is for a few replicates whose differences are themselves means over many
  episodes (training seeds of a model, say), so close to normal, where the bootstrap over so few
  values runs far too narrow.

``sided`` reads ``level`` two ways. ``"two"``: [lo, hi] is the two-sided interval at ``level``,
so each end is a one-sided bound at (1 + level)/2. ``"lower"`` / ``"upper"``: lo and hi are each a
one-sided bound at ``level`` (P(true mean < lo) ≈ 1 − level, and likewise above hi), so [lo, hi]
is the two-sided interval at 2·level − 1; ``sided`` names the bound that states the claim
("lower" for "A is at least B", shown as ``≥ lo``). Both ends are kept so that a one-sided claim
can still be found contradicted.

The verdict (``verdict``) of a claim about the true mean difference Δ = E[a − b]:

* direction ``"greater"`` claims Δ > −margin; direction ``"less"`` claims Δ < +margin. With
  margin = 0 these are "A beats B" / "A is below B". With margin > 0, "greater" is the
  non-inferiority ("at least") claim: A is no worse than B by more than ``margin``.
* **held**: the whole interval lies on the claimed side of the bound (greater: lo > −margin;
  less: hi < margin);
* **contradicted**: the whole interval lies on the other side (greater: hi < −margin;
  less: lo > margin);
* **not resolved**: the interval contains the bound (or touches it).

So an "at least" claim, A ≥ B − δ, is decided with ``paired_difference(a, b, sided="lower")``
and ``verdict(d, "greater", margin=δ)``: held iff the one-sided 95 % lower bound of A − B exceeds
−δ (a one-sided test at 5 %), contradicted iff the one-sided 95 % upper bound is below −δ (A is
worse than B by more than the margin, also at 5 %), and not resolved otherwise.

``pooled_difference`` pools cells (e.g. every (condition, task)): the pairs are formed per seed
within each cell, then all per-episode differences enter one interval. The interval treats the
pooled differences as one sample, so differences between cells' means widen it: it is
conservative when cells differ, never narrower than a stratified interval would be on average.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

SIDED = ("two", "lower", "upper")
METHODS = ("auto", "normal", "bootstrap", "t")
DIRECTIONS = ("greater", "less")
VERDICTS = ("held", "not resolved", "contradicted")
SMALL_N = 30
"""Below this many pairs, ``method="auto"`` uses the bootstrap instead of the normal interval."""
N_BOOT = 10_000
"""Bootstrap resamples; the percentile ends then move by well under 1 % of the sd between seeds."""


@dataclass(frozen=True)
class PairedDiff:
    """The mean paired difference a − b over n shared seeds, with its interval."""

    mean: float
    """Mean of the per-seed differences a_i − b_i."""
    lo: float
    """Lower end of the interval (see the module docstring for how ``sided`` reads it)."""
    hi: float
    """Upper end of the interval."""
    n: int
    """Number of pairs (seeds, or episodes pooled over cells)."""
    level: float
    """Confidence level: two-sided for sided="two", of each one-sided bound otherwise."""
    method: str
    """"normal" or "bootstrap": which interval was computed."""
    sided: str = "two"
    """"two", or "lower"/"upper": the one-sided bound that states the claim."""

    def text(self, digits: int = 3) -> str:
        """E.g. ``+0.120 [+0.050, +0.190] (95% two-sided, paired normal, n=60)``."""

        def f(x: float) -> str:
            return f"{x:+.{digits}f}"

        pct = f"{100 * self.level:g}%"
        if self.sided == "two":
            span = f"[{f(self.lo)}, {f(self.hi)}]"
            kind = f"{pct} two-sided"
        elif self.sided == "lower":
            span = f"≥ {f(self.lo)}"
            kind = f"{pct} one-sided"
        else:
            span = f"≤ {f(self.hi)}"
            kind = f"{pct} one-sided"
        return f"{f(self.mean)} {span} ({kind}, paired {self.method}, n={self.n})"


def _outcomes(name: str, values: Any) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise VlasteerError(f"{name} must be a 1-D array with one outcome per seed, got shape {arr.shape}.")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise VlasteerError(
            f"{name} has {bad.size} non-finite outcome(s) (first at index {bad[0]}); "
            "drop those seeds from both methods before comparing."
        )
    return arr


def _differences(a: Any, b: Any) -> np.ndarray:
    x = _outcomes("a", a)
    y = _outcomes("b", b)
    if x.shape != y.shape:
        raise VlasteerError(
            f"a has {x.size} outcomes but b has {y.size}; a paired difference needs one outcome "
            "of each method per shared seed, in the same seed order."
        )
    return x - y


def _check_level(level: float, sided: str) -> float:
    low = 0.5 if sided != "two" else 0.0
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not low < level < 1.0:
        raise ConfigError(
            f"level must be a number strictly between {low:g} and 1 for sided={sided!r} "
            f"(e.g. 0.95), got {level!r}."
        )
    return float(level)


def _interval(d: np.ndarray, *, level: float, sided: str, seed: int, method: str) -> PairedDiff:
    sided = check_name("interval side", sided, SIDED)
    method = check_name("interval method", method, METHODS)
    level = _check_level(level, sided)
    n = int(d.size)
    if n < 2:
        raise VlasteerError(f"a paired interval needs at least 2 shared seeds, got {n}; run more seeds.")
    if method == "auto":
        method = "normal" if n >= SMALL_N else "bootstrap"
    tail = (1.0 - level) / 2.0 if sided == "two" else 1.0 - level
    mean = float(d.mean())
    if method in ("normal", "t"):
        z = NormalDist().inv_cdf(1.0 - tail) if method == "normal" else student_t_quantile(1.0 - tail, n - 1)
        half = z * float(d.std(ddof=1)) / math.sqrt(n)
        lo, hi = mean - half, mean + half
    else:
        rng = np.random.default_rng(seed)
        means = d[rng.integers(0, n, size=(N_BOOT, n))].mean(axis=1)
        lo, hi = (float(v) for v in np.quantile(means, [tail, 1.0 - tail]))
    return PairedDiff(mean=mean, lo=float(lo), hi=float(hi), n=n, level=level, method=method, sided=sided)


def student_t_cdf(x: float, df: int) -> float:
    """P(T ≤ x) for Student's t with an integer ``df`` ≥ 1, in closed form (Abramowitz and Stegun 26.7.3-4).

    Hand-written because it is all vlasteer needs of scipy, which is not a dependency."""
    if df < 1:
        raise VlasteerError(f"Student's t needs at least 1 degree of freedom, got {df}")
    theta = math.atan(x / math.sqrt(df))
    c2, s = math.cos(theta) ** 2, math.sin(theta)
    if df % 2:  # odd: theta plus sin(theta) cos(theta) times 1 + (2/3) c2 + (2*4)/(3*5) c2^2 + ...
        term, total = 1.0, 1.0 if df > 1 else 0.0
        for k in range(1, (df - 1) // 2):
            term *= c2 * (2 * k) / (2 * k + 1)
            total += term
        a = (theta + s * math.cos(theta) * total) * 2 / math.pi
    else:  # even: sin(theta) times 1 + (1/2) c2 + (1*3)/(2*4) c2^2 + ...
        term, total = 1.0, 1.0
        for k in range(1, df // 2):
            term *= c2 * (2 * k - 1) / (2 * k)
            total += term
        a = s * total
    return 0.5 + a / 2


def student_t_quantile(p: float, df: int) -> float:
    """The x with P(T ≤ x) = p for Student's t on ``df`` degrees of freedom (bisection on the CDF)."""
    if not 0.0 < p < 1.0:
        raise VlasteerError(f"a quantile needs 0 < p < 1, got {p}")
    lo, hi = -1.0, 1.0
    while student_t_cdf(lo, df) > p:
        lo *= 2
    while student_t_cdf(hi, df) < p:
        hi *= 2
    for _ in range(200):
        mid = (lo + hi) / 2
        if student_t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, abs(mid)):
            break
    return (lo + hi) / 2


def align_seeds(a: Mapping[Any, float], b: Mapping[Any, float]) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) outcomes on the seeds both methods ran, in sorted seed order; a, b: seed → outcome.

    A seed one method lacks (its episode failed to run) drops out of both, so the pairs stay pairs.
    """
    shared = sorted(set(a) & set(b))
    if not shared:
        raise VlasteerError(
            f"the two methods share no seed ({len(a)} and {len(b)} seeds); run both on the same seed block."
        )
    return np.array([float(a[k]) for k in shared]), np.array([float(b[k]) for k in shared])


def paired_difference(
    a: Any,
    b: Any,
    *,
    level: float = 0.95,
    sided: str = "two",
    seed: int = 0,
    method: str = "auto",
) -> PairedDiff:
    """The mean of a − b over shared seeds with its interval; a, b: (n,) outcomes in seed order.

    ``method="auto"`` takes the normal interval for n ≥ ``SMALL_N`` and the seeded bootstrap over
    seeds below; the result's ``method`` says which. ``seed`` seeds only the bootstrap.
    """
    return _interval(_differences(a, b), level=level, sided=sided, seed=seed, method=method)


def pooled_difference(
    cells: Sequence[tuple[Any, Any]] | Mapping[Any, tuple[Any, Any]],
    *,
    level: float = 0.95,
    sided: str = "two",
    seed: int = 0,
    method: str = "auto",
) -> PairedDiff:
    """Pool several cells' paired differences: pair per seed within each cell, then one interval.

    ``cells``: (a, b) per cell, or a mapping cell name → (a, b), each aligned on that cell's own
    seeds (cells may have different seed counts). The mean weights cells by their pair counts.
    """
    items = list(cells.items()) if isinstance(cells, Mapping) else list(enumerate(cells))
    if not items:
        raise VlasteerError("pooled_difference needs at least one cell of (a, b) outcomes.")
    diffs = []
    for name, pair in items:
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise VlasteerError(f"cell {name!r} must be a pair (a, b) of outcome arrays.")
        try:
            diffs.append(_differences(*pair))
        except VlasteerError as err:
            raise VlasteerError(f"cell {name!r}: {err}") from None
    return _interval(np.concatenate(diffs), level=level, sided=sided, seed=seed, method=method)


def verdict(d: PairedDiff, direction: str = "greater", margin: float = 0.0) -> str:
    """ "held", "not resolved" or "contradicted" for the claim Δ > −margin ("greater") or
    Δ < margin ("less"); see the module docstring for the rule."""
    direction = check_name("claim direction", direction, DIRECTIONS)
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0.0 <= margin < math.inf:
        raise ConfigError(
            f"margin must be a finite number ≥ 0 (0 for 'beats', δ > 0 for 'at least'), got {margin!r}."
        )
    if math.isnan(d.lo) or math.isnan(d.hi):
        return "not resolved"
    if direction == "greater":
        bound = -float(margin)
        if d.lo > bound:
            return "held"
        if d.hi < bound:
            return "contradicted"
    else:
        bound = float(margin)
        if d.hi < bound:
            return "held"
        if d.lo > bound:
            return "contradicted"
    return "not resolved"
