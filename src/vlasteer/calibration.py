"""The Calibrator seam: conformal refusal for the improvement head (the paper's Phase 3).

The improvement head scores an initial state, s = ψ(o_0, task). On a held-out calibration set
with Monte Carlo improvements Δ̂, label Y = 1{Δ̂ ≥ 0} (Y = 0: steering was harmful). The paper's
class-conditional conformal rule (appendix "Conformal Guarantee for Calibrated Refusal"):

    sort the m harmful scores s⁰_(1) ≤ … ≤ s⁰_(m);  k = ⌈(m + 1)(1 − α)⌉;
    q̂ = s⁰_(k), or q̂ = +∞ if k > m;           steer iff ψ ≥ q̂.

Under exchangeability (and continuous scores) P(ψ(X) ≥ q̂ | Y = 0) ≤ α, marginally over the
calibration draw. Beyond the paper, this module also offers

* ``method="pac"``: the smallest order statistic whose FPR is ≤ α with probability ≥ 1 − δ over
  the calibration draw (an exact binomial / Clopper–Pearson bound on the order statistic, i.e. a
  training-conditional guarantee), and
* Mondrian (per-task) calibration: one threshold per group, with a documented fallback for groups
  with too few harmful examples or never seen in calibration.

It also holds the one steering gate, ``ImprovementGate`` (ψ from the LFP's features at o_0, then the
threshold: NR, RFT and CP differ only in the threshold), which ``language_sources.Steered``, the
deployment's ``deploy.steering`` wrappers and the proxy call; the paper's confusion-matrix metrics;
and the α sweep of experiment E4.
Everything here is pure numpy; see ``docs/calibration.md``.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from fractions import Fraction
from pathlib import Path
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

METHODS = ("conformal", "pac")
FALLBACKS = ("never", "pooled")
FORMAT = "vlasteer.threshold/1"


class CalibrationWarning(UserWarning):
    """The calibration set cannot support steering (too few harmful examples for this α)."""


# --------------------------------------------------------------------------------------------
# Order-statistic arithmetic (exact, no float error in ⌈(m + 1)(1 − α)⌉)
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Thresholds
# --------------------------------------------------------------------------------------------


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
# Metrics: the paper's confusion matrix and the E4 α sweep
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
