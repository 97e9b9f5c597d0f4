"""KL confidence bounds for Bernoulli success rates, used by the adaptive best-arm methods.

``kl_bounds`` gives each arm's (lower, upper) bound by bisection and ``exploration_rate`` the β
they are taken at. The methods that use them (LUCB, elimination) live in ``best_arm.py``; the
search's config and value types in ``best_arm_config.py``.
"""

from __future__ import annotations

import math

import numpy as np


def _kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    p = np.minimum(np.maximum(p, 1e-12), 1 - 1e-12)
    q = np.minimum(np.maximum(q, 1e-12), 1 - 1e-12)
    return p * np.log(p / q) + (1 - p) * np.log((1 - p) / (1 - q))


def kl_bounds(successes: np.ndarray, pulls: np.ndarray, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (K,): the q with pulls · kl(p̂, q) ≤ beta farthest below / above p̂ (bisection)."""
    pulls = np.asarray(pulls, dtype=np.float64)
    k = pulls.size
    n = np.maximum(pulls, 1e-12)
    p = np.asarray(successes, dtype=np.float64) / n
    # one bisection for both sides: the first K entries search above p̂, the last K below
    pp = np.concatenate([p, p])
    level = np.concatenate([beta / n, beta / n])
    up = np.arange(2 * k) < k
    lo = np.where(up, pp, 0.0)
    hi = np.where(up, 1.0, pp)
    for _ in range(30):  # 2^-30: far below any gap that matters
        mid = (lo + hi) / 2
        inside = _kl(pp, mid) <= level
        move_lo = inside == up  # above p̂: inside moves the low end up; below p̂: outside does
        lo = np.where(move_lo, mid, lo)
        hi = np.where(move_lo, hi, mid)
    upper, lower = hi[:k], lo[k:]
    unpulled = pulls == 0
    return np.where(unpulled, 0.0, lower), np.where(unpulled, 1.0, upper)


def exploration_rate(total_pulls: int, n_arms: int, delta: float) -> float:
    """β(t, δ) = log((1 + log t) / δ), the rate Kaufmann & Kalyanakrishnan (2013) use in their
    experiments with KL-LUCB. It is a practical choice, not a worst-case anytime bound (that
    would add a union over the arms and a polynomial in t, and never certify anything within the
    paper's budgets); ``bench/search_efficiency.py`` measures the error rate it gives."""
    del n_arms  # kept in the signature so a stricter rate can union over the arms
    return math.log((1.0 + math.log(max(total_pulls, 1))) / delta)


__all__ = [
    "exploration_rate",
    "kl_bounds",
]
