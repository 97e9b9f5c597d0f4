"""Order-statistic arithmetic of the conformal and PAC threshold rules, exact and pure Python.

``conformal_rank`` is the paper's k = ⌈(m + 1)(1 − α)⌉ (computed with fractions, so no float error
moves k), ``min_harmful_examples`` the fewest harmful calibration examples for which k ≤ m;
``pac_rank`` / ``pac_min_harmful_examples`` are the same for the training-conditional (PAC) rule,
from the binomial tail ``binomial_sf``. The thresholds built from these ranks are in ``thresholds.py``;
the Calibrator seam, the steering gate and the confusion-matrix metrics in ``calibration.py``.
"""

from __future__ import annotations

import math
from fractions import Fraction


def _exact(alpha: float) -> Fraction:
    # Fraction(0.1) is the binary float 0.1000000000000000055…, and 1 - 0.1 in floats is
    # 0.9000000000000000222…, so (m + 1)(1 - α) for m = 9 would round up to k = 10. Reading the
    # shortest decimal repr gives the value the user typed (1/10), which is what the rule means.
    return Fraction(repr(float(alpha)))


def conformal_rank(m: int, alpha: float) -> int:
    """k = ⌈(m + 1)(1 − α)⌉, computed exactly; k > m means "never steer"."""
    x = (m + 1) * (1 - _exact(alpha))
    return -((-x.numerator) // x.denominator)


def min_harmful_examples(alpha: float) -> int:
    """⌈1/α⌉ − 1: the fewest harmful calibration examples for which k ≤ m (so steering is possible)."""
    x = 1 / _exact(alpha)
    return -((-x.numerator) // x.denominator) - 1


def _log_binom_pmf(i: int, n: int, p: float) -> float:
    if p <= 0.0:
        return 0.0 if i == 0 else -math.inf
    if p >= 1.0:
        return 0.0 if i == n else -math.inf
    return (
        math.lgamma(n + 1)
        - math.lgamma(i + 1)
        - math.lgamma(n - i + 1)
        + i * math.log(p)
        + (n - i) * math.log1p(-p)
    )


def binomial_sf(k: int, n: int, p: float) -> float:
    """P(Binomial(n, p) ≥ k), summed in log space (stable for n in the thousands)."""
    if k <= 0:
        return 1.0
    if k > n:
        return 0.0
    logs = [_log_binom_pmf(i, n, p) for i in range(k, n + 1)]
    top = max(logs)
    if top == -math.inf:
        return 0.0
    return min(1.0, math.exp(top) * sum(math.exp(v - top) for v in logs))


def pac_rank(m: int, alpha: float, delta: float) -> int:
    """Smallest k with P(FPR(s⁰_(k)) > α) ≤ δ; m + 1 when no order statistic qualifies.

    For continuous scores FPR(s⁰_(k)) = 1 − U_(k), with U_(k) the k-th of m uniforms, and
    U_(k) < 1 − α iff at least k of the m uniforms fall below 1 − α. So the failure probability
    is exactly P(Binomial(m, 1 − α) ≥ k), which decreases in k.
    """
    p = float(1 - _exact(alpha))
    logs = [_log_binom_pmf(i, m, p) for i in range(m + 1)]
    top = max(logs)
    tail = 0.0  # P(Bin ≥ k) / exp(top), accumulated from k = m down
    best = m + 1
    for k in range(m, 0, -1):
        tail += math.exp(logs[k] - top)
        if tail * math.exp(top) > delta:
            break
        best = k
    return best


def pac_min_harmful_examples(alpha: float, delta: float) -> int:
    """Fewest harmful examples for which the PAC rule can steer: the smallest m with (1 − α)^m ≤ δ."""
    p = float(1 - _exact(alpha))
    m = max(1, math.ceil(math.log(delta) / math.log(p)))
    while m > 1 and p ** (m - 1) <= delta:  # guard the float log ratio on both sides
        m -= 1
    while p**m > delta:
        m += 1
    return m
