"""Calibrated steering thresholds: steer iff ψ ≥ q̂, one q̂ (``Threshold``) or one per task (``MondrianThreshold``).

``conformal_threshold`` builds the paper's class-conditional conformal threshold (or, ``method="pac"``,
the training-conditional one) from calibration scores ψ and improvements Δ̂; ``mondrian_threshold``
builds one per group (task), with a documented fallback for groups with too few harmful examples or
never seen in calibration. Both kinds save to and load from JSON (format ``vlasteer.threshold/1``,
``load_threshold`` reads either). The ranks k they pick come from ``conformal_ranks.py``; the
Calibrator seam that fits them, the steering gate and the confusion-matrix metrics are in
``calibration.py``.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.config import write_json
from vlasteer.conformal_ranks import conformal_rank
from vlasteer.conformal_ranks import min_harmful_examples
from vlasteer.conformal_ranks import pac_min_harmful_examples
from vlasteer.conformal_ranks import pac_rank
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

METHODS = ("conformal", "pac")
FALLBACKS = ("never", "pooled")
FORMAT = "vlasteer.threshold/1"


class CalibrationWarning(UserWarning):
    """The calibration set cannot support steering (too few harmful examples for this α)."""


def _as_scores(name: str, values: Any) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = arr[None]
    if arr.ndim != 1:
        raise VlasteerError(
            f"{name} must be a 1-D array of numbers, got shape {arr.shape}; pass one value per example."
        )
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise VlasteerError(
            f"{name} has {bad.size} non-finite value(s) (first at index {bad[0]}: {arr[bad[0]]}); "
            "drop or recompute those examples before calibrating."
        )
    return arr


def _check_alpha(alpha: float, name: str = "alpha") -> float:
    if not isinstance(alpha, (int, float)) or isinstance(alpha, bool) or not 0.0 < float(alpha) < 1.0:
        raise ConfigError(f"{name} must be a number strictly between 0 and 1 (e.g. 0.1), got {alpha!r}.")
    return float(alpha)


def _groups(groups: Any, n: int, name: str = "groups") -> list[str]:
    if isinstance(groups, str):
        return [groups] * n
    out = [str(g) for g in groups]
    if len(out) != n:
        raise VlasteerError(
            f"{name} has {len(out)} entries but there are {n} scores; pass one group (task) per score."
        )
    return out


@dataclass(frozen=True)
class Threshold:
    """A calibrated steering threshold: steer iff ψ ≥ ``q_hat``.

    Built by ``conformal_threshold`` (method "conformal" or "pac") or ``Threshold.fixed`` (the
    paper's uncalibrated variants: RFT steers iff ψ ≥ 0; NR never refuses, q̂ = −∞).
    """

    q_hat: float
    """The threshold; +inf means never steer, -inf means always steer."""
    method: str
    """"conformal" (the paper), "pac" (training-conditional), or "fixed" (not calibrated)."""
    alpha: float | None = None
    """Target false-positive rate P(steer | harmful)."""
    delta: float | None = None
    """PAC only: the bound holds with probability ≥ 1 − delta over the calibration draw."""
    m: int = 0
    """Harmful calibration examples (Y = 0)."""
    k: int = 0
    """Rank of q̂ among the sorted harmful scores (1-based); k > m gives q̂ = +inf."""
    n_cal: int = 0
    """Calibration examples, harmful and helpful."""
    scores: tuple[float, ...] = ()
    """ψ of every calibration example, in input order."""
    labels: tuple[int, ...] = ()
    """Y = 1{Δ̂ ≥ 0} of every calibration example (1 helpful, 0 harmful)."""
    warning: str | None = None
    """Why this threshold never steers, when it cannot."""

    @classmethod
    def fixed(cls, q_hat: float) -> Threshold:
        """An uncalibrated threshold: 0.0 is the paper's RFT rule, -inf never refuses (NR)."""
        if math.isnan(q_hat):
            raise ConfigError(
                "a fixed threshold cannot be NaN; use -inf to always steer or +inf to never steer."
            )
        return cls(q_hat=float(q_hat), method="fixed")

    @property
    def never_steers(self) -> bool:
        return self.q_hat == math.inf

    def steer(self, scores: Any, groups: Any = None) -> np.ndarray:
        """(N,) bool: steer iff score ≥ q̂. ``groups`` is accepted for a uniform interface and ignored."""
        del groups
        return _as_scores("scores", scores) >= self.q_hat

    def to_json(self) -> dict[str, Any]:
        """A plain dict; q̂ = ±inf is written as the strings "inf" / "-inf" (JSON has no infinity)."""
        return {
            "format": FORMAT,
            "kind": "threshold",
            "q_hat": _float_to_json(self.q_hat),
            "method": self.method,
            "alpha": self.alpha,
            "delta": self.delta,
            "m": self.m,
            "k": self.k,
            "n_cal": self.n_cal,
            "scores": list(self.scores),
            "labels": list(self.labels),
            "warning": self.warning,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Threshold:
        _check_format(data, "threshold")
        return cls(
            q_hat=_float_from_json(data["q_hat"], "q_hat"),
            method=str(data["method"]),
            alpha=None if data.get("alpha") is None else float(data["alpha"]),
            delta=None if data.get("delta") is None else float(data["delta"]),
            m=int(data.get("m", 0)),
            k=int(data.get("k", 0)),
            n_cal=int(data.get("n_cal", 0)),
            scores=tuple(float(s) for s in data.get("scores", ())),
            labels=tuple(int(y) for y in data.get("labels", ())),
            warning=data.get("warning"),
        )

    def summary(self) -> str:
        """One line for reports: α, m harmful of n, k and q̂."""
        return f"α={self.alpha}, m={self.m} harmful of n={self.n_cal}, k={self.k}, q̂={self.q_hat:.4g}"

    def save(self, path: str | Path) -> Path:
        return write_json(path, self.to_json())


@dataclass(frozen=True)
class MondrianThreshold:
    """One threshold per group (task): steer iff ψ ≥ q̂[group].

    A group whose own threshold is +inf (too few harmful examples) or that calibration never saw
    follows ``fallback``: "never" refuses there (keeps the per-group guarantee: FPR ≤ α within
    every group), "pooled" uses the threshold calibrated on all groups together (only the
    marginal guarantee over the group mixture then covers those groups).
    """

    per_group: Mapping[str, Threshold]
    """Group name -> its own threshold, calibrated on that group's examples only."""
    pooled: Threshold
    """The threshold calibrated on all examples, used by the "pooled" fallback."""
    fallback: str = "never"
    """"never" or "pooled": what groups without a usable threshold of their own do."""
    prompt_groups: Mapping[str, str] = field(default_factory=dict)
    """Prompt text -> group, for gates that see the episode's instruction rather than its task name (every
    paraphrase of a calibrated task maps to that task); a name not in it is taken as the group itself."""

    @property
    def alpha(self) -> float | None:
        return self.pooled.alpha

    @property
    def method(self) -> str:
        return self.pooled.method

    @property
    def warning(self) -> str | None:
        """The groups that cannot steer on their own threshold, and why (None when every group can)."""
        found = [f"{g}: {t.warning}" for g, t in sorted(self.per_group.items()) if t.warning]
        return "; ".join(found) or None

    def summary(self) -> str:
        """One line for reports: the rule and each group's q̂ (fallback groups named)."""
        parts = ", ".join(
            f"{g} q̂={t.q_hat:.4g} (m={t.m})" + ("" if not t.never_steers else f" -> {self.fallback}")
            for g, t in sorted(self.per_group.items())
        )
        return f"per task (Mondrian), α={self.alpha}, fallback {self.fallback}: {parts}"

    def threshold_for(self, group: str) -> float:
        group = self.prompt_groups.get(group, group)
        own = self.per_group.get(group)
        if own is not None and not own.never_steers:
            return own.q_hat
        return self.pooled.q_hat if self.fallback == "pooled" else math.inf

    def steer(self, scores: Any, groups: Any = None) -> np.ndarray:
        """(N,) bool for N scores and their N groups (a single string applies to all)."""
        s = _as_scores("scores", scores)
        if groups is None:
            raise VlasteerError(
                "this threshold was calibrated per task (Mondrian); pass groups=[task of each score]."
            )
        q = np.array([self.threshold_for(g) for g in _groups(groups, s.size)], dtype=np.float64)
        return s >= q

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "kind": "mondrian",
            "fallback": self.fallback,
            "pooled": self.pooled.to_json(),
            "per_group": {g: t.to_json() for g, t in self.per_group.items()},
            "prompt_groups": dict(self.prompt_groups),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> MondrianThreshold:
        _check_format(data, "mondrian")
        return cls(
            per_group={str(g): Threshold.from_json(t) for g, t in data["per_group"].items()},
            pooled=Threshold.from_json(data["pooled"]),
            fallback=check_name("fallback", str(data["fallback"]), FALLBACKS),
            prompt_groups={str(p): str(g) for p, g in (data.get("prompt_groups") or {}).items()},
        )

    def save(self, path: str | Path) -> Path:
        return write_json(path, self.to_json())


AnyThreshold = Threshold | MondrianThreshold


def _float_to_json(x: float) -> float | str:
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return float(x)


def _float_from_json(x: Any, name: str) -> float:
    try:
        out = float(x)
    except (TypeError, ValueError):
        raise VlasteerError(
            f"threshold field {name!r} must be a number or 'inf'/'-inf', got {x!r}."
        ) from None
    if math.isnan(out):
        raise VlasteerError(f"threshold field {name!r} is NaN; recalibrate (`vlasteer calibrate`).")
    return out


def _check_format(data: Mapping[str, Any], kind: str) -> None:
    if data.get("format") != FORMAT or data.get("kind") != kind:
        raise VlasteerError(
            f"not a vlasteer {kind} threshold (format={data.get('format')!r}, kind={data.get('kind')!r}); "
            f"expected format {FORMAT!r}. Recalibrate, or use load_threshold for either kind."
        )


def load_threshold(path_or_data: str | Path | Mapping[str, Any]) -> AnyThreshold:
    """Read a threshold written by ``save`` (either kind)."""
    if isinstance(path_or_data, Mapping):
        data = path_or_data
    else:
        path = Path(path_or_data)
        if not path.is_file():
            raise VlasteerError(f"no threshold file at {path}; run `vlasteer calibrate` first.")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise VlasteerError(f"{path} is not valid JSON ({err}); recalibrate to rewrite it.") from None
    kind = data.get("kind") if isinstance(data, Mapping) else None
    if kind == "mondrian":
        return MondrianThreshold.from_json(data)
    return Threshold.from_json(data)


def conformal_threshold(
    scores: Any,
    delta_hat: Any,
    alpha: float,
    *,
    method: str = "conformal",
    delta: float = 0.1,
) -> Threshold:
    """The steering threshold from calibration scores s = ψ(X) (N,) and improvements Δ̂ (N,).

    ``method="conformal"`` is the paper's rule, k = ⌈(m + 1)(1 − α)⌉, controlling FPR ≤ α in
    expectation over the calibration draw. ``method="pac"`` picks the smallest k whose FPR is
    ≤ α with probability ≥ 1 − ``delta`` over the draw (stricter; needs more harmful examples).
    If k > m the threshold is +inf (never steer) and a ``CalibrationWarning`` says how many
    harmful examples are needed.
    """
    alpha = _check_alpha(alpha)
    method = check_name("calibration method", method, METHODS)
    s = _as_scores("scores", scores)
    d = _as_scores("delta_hat", delta_hat)
    if s.shape != d.shape:
        raise VlasteerError(f"scores has {s.size} entries but delta_hat has {d.size}; pass one Δ̂ per score.")
    labels = (d >= 0).astype(np.int64)  # Δ̂ = 0 counts as not harmful, as in the paper
    harmful = np.sort(s[labels == 0], kind="stable")
    m = int(harmful.size)
    if method == "conformal":
        k = conformal_rank(m, alpha)
        need = min_harmful_examples(alpha)
    else:
        delta = _check_alpha(delta, "delta")
        k = pac_rank(m, alpha, delta)
        need = pac_min_harmful_examples(alpha, delta)
    warning = None
    if k > m:
        q_hat = math.inf
        rule = (
            f"⌈1/α⌉ − 1 = {need}"
            if method == "conformal"
            else f"{need} for the PAC rule at δ={delta} (the smallest m with (1 − α)^m ≤ δ)"
        )
        warning = (
            f"only {m} harmful calibration example(s) (Δ̂ < 0) at α={alpha}: at least {rule} are needed "
            "before the system will ever steer, so q̂ = +inf and it always refuses. Collect more "
            "calibration episodes or raise alpha."
        )
        warnings.warn(warning, CalibrationWarning, stacklevel=2)
    else:
        q_hat = float(harmful[k - 1])
    return Threshold(
        q_hat=q_hat,
        method=method,
        alpha=alpha,
        delta=float(delta) if method == "pac" else None,
        m=m,
        k=int(k),
        n_cal=int(s.size),
        scores=tuple(float(x) for x in s),
        labels=tuple(int(y) for y in labels),
        warning=warning,
    )


def mondrian_threshold(
    scores: Any,
    delta_hat: Any,
    groups: Any,
    alpha: float,
    *,
    method: str = "conformal",
    delta: float = 0.1,
    fallback: str = "never",
) -> MondrianThreshold:
    """Per-group (per-task) thresholds, each from that group's calibration examples only.

    Groups whose own threshold is +inf warn (once each) and follow ``fallback`` at steer time.
    """
    fallback = check_name("fallback", fallback, FALLBACKS)
    s = _as_scores("scores", scores)
    d = _as_scores("delta_hat", delta_hat)
    if s.shape != d.shape:
        raise VlasteerError(f"scores has {s.size} entries but delta_hat has {d.size}; pass one Δ̂ per score.")
    g = np.array(_groups(groups, s.size))
    with warnings.catch_warnings():
        # the pooled threshold is a fallback; its own shortfall is reported per group below
        warnings.simplefilter("ignore", CalibrationWarning)
        pooled = conformal_threshold(s, d, alpha, method=method, delta=delta)
    per_group: dict[str, Threshold] = {}
    for name in sorted(set(g.tolist())):
        mask = g == name
        per_group[name] = conformal_threshold(s[mask], d[mask], alpha, method=method, delta=delta)
    return MondrianThreshold(per_group=per_group, pooled=pooled, fallback=fallback)
