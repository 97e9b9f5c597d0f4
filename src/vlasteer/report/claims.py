"""The paper's claims, each decided from this run's episodes by a paired interval and a stated rule.

Every comparison of two methods is a paired difference on the seeds both ran (``report/pairs.py``):
per combination the two arms' episodes are matched by seed, the per-episode differences of all
combinations are pooled, and ``vlasteer.stats.paired`` gives the mean with its 95 % interval (normal,
or a seeded bootstrap over episodes below 30 pairs; the evidence says which). The verdict is
three-valued (``stats.paired.verdict``):

- *held*: the interval lies on the claimed side;
- *not resolved*: it contains the bound;
- *contradicted*: it lies on the other side.

"A beats B" uses the two-sided 95 % interval and bound 0. "At least" claims (Q1-scaling, the FPR
bound) state a margin and use a one-sided 95 % interval. A claim whose experiment did not run, or
whose records have no pairs, is *not measured*. Nothing here knows the expected answer: reverse
the effect and the verdict reverses.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from vlasteer.methods import label
from vlasteer.report import data
from vlasteer.report.pairs import Arm
from vlasteer.report.pairs import Cells
from vlasteer.report.pairs import means
from vlasteer.report.pairs import n_pairs
from vlasteer.report.pairs import paired_cells
from vlasteer.results import Experiment
from vlasteer.results import episodes
from vlasteer.stats.paired import PairedDiff
from vlasteer.stats.paired import paired_difference
from vlasteer.stats.paired import pooled_difference
from vlasteer.stats.paired import verdict

HELD = "held"
NOT_RESOLVED = "not resolved"
CONTRADICTED = "contradicted"
NOT_MEASURED = "not measured"
VERDICTS = (HELD, NOT_RESOLVED, CONTRADICTED, NOT_MEASURED)

LEVEL = 0.95
SCALING_MARGIN = 0.05
"""Q1-scaling: "matches or beats" means RFT falls short of VLA-SFT by less than 5 pp."""
FPR_MARGIN = 0.05
"""Q2-fpr / Q2-track: "FPR ≤ α" means the FPR exceeds α by less than 5 pp."""

BEATS_RULE = (
    "paired difference A − B on shared seeds, 95 % two-sided interval: held if it lies above 0, "
    "contradicted if below 0, not resolved if it contains 0"
)


def at_least_rule(margin: float) -> str:
    return (
        f"paired difference A − B on shared seeds with margin δ = {100 * margin:g} pp: held if the one-sided "
        f"95 % lower bound is above −δ, contradicted if the one-sided 95 % upper bound is below −δ, else "
        "not resolved"
    )


@dataclass(frozen=True)
class Claim:
    id: str
    question: str
    """"Q1", "Q2" or "Q3"."""
    statement: str
    verdict: str
    """One of ``VERDICTS``."""
    evidence: str
    """The numbers the verdict rests on, in words, with the interval."""
    rule: str
    experiments: tuple[str, ...]
    interval: PairedDiff | None = None
    """The interval the verdict was read from (None when not measured or decided otherwise)."""
    margin: float = 0.0


def pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def interval_text(d: PairedDiff, unit: str = "pp") -> str:
    """E.g. "+5.2 pp, 95 % CI [+1.0, +9.4] (paired normal, n = 168)"; one-sided: "≥ +1.0"."""
    scale = 100.0 if unit == "pp" else 1.0

    def f(x: float) -> str:
        return f"{scale * x:+.1f}"

    if d.sided == "two":
        span = f"{100 * d.level:g} % CI [{f(d.lo)}, {f(d.hi)}]"
    elif d.sided == "lower":
        span = f"one-sided {100 * d.level:g} % bound ≥ {f(d.lo)} (upper {f(d.hi)})"
    else:
        span = f"one-sided {100 * d.level:g} % bound ≤ {f(d.hi)} (lower {f(d.lo)})"
    return f"{f(d.mean)} {unit}, {span} (paired {d.method}, n = {d.n})"


def _not_measured(cid: str, q: str, statement: str, why: str, rule: str, exps: tuple[str, ...]) -> Claim:
    return Claim(cid, q, statement, NOT_MEASURED, why, rule, exps)


def _compare(
    cid: str,
    q: str,
    statement: str,
    cells: Cells,
    names: tuple[str, str],
    exps: tuple[str, ...],
    where: str,
    missing: str,
    margin: float = 0.0,
    unit: str = "pp",
) -> Claim:
    """The claim "A beats B" (margin 0) or "A is at least B − margin" on paired ``cells``."""
    rule = BEATS_RULE if margin == 0 else at_least_rule(margin)
    if n_pairs(cells) < 2:
        return _not_measured(cid, q, statement, missing, rule, exps)
    sided = "two" if margin == 0 else "lower"
    d = pooled_difference(cells, level=LEVEL, sided=sided, seed=0)
    a, b = means(cells)
    value = (lambda x: pct(x)) if unit == "pp" else (lambda x: f"{x:.1f}")
    evidence = (
        f"{where}: {names[0]} {value(a)} vs {names[1]} {value(b)} on {d.n} paired episodes; "
        f"{names[0]} − {names[1]} = {interval_text(d, unit)}"
    )
    return Claim(cid, q, statement, verdict(d, "greater", margin), evidence, rule, exps, d, margin)


def _absent(exps: Mapping[str, Experiment], eid: str, what: str) -> str:
    if eid not in exps:
        return f"{eid} was not run."
    return f"{eid} has no {what} in this run."


def q1_id_ood(exps: Mapping[str, Experiment], rival: str, ood: bool) -> Claim:
    where = "out of distribution" if ood else "in distribution"
    cid = f"Q1-{'ood' if ood else 'id'}-{rival.replace('_', '-')}"
    statement = f"RFT beats {label(rival)} {where} (ID = the LFP's training scene, pooled over conditions)."
    exp = exps.get("E1")
    ids = set(exp.series.get("id_conditions", [])) if exp is not None else set()
    records = episodes(exp)
    cells = paired_cells(records, Arm("rft"), Arm(rival), where=lambda r: (r.condition not in ids) == ood)
    conds = sorted({c[0] for c in cells})
    missing = _absent(exps, "E1", f"paired RFT and {label(rival)} episodes {where}")
    return _compare(
        cid,
        "Q1",
        statement,
        cells,
        ("RFT", label(rival)),
        ("E1",),
        f"pooled over {', '.join(conds)}",
        missing,
    )


def q1_compose(exps: Mapping[str, Experiment]) -> Claim:
    statement = "RFT steers the VLA in unseen Compose tasks: it beats the VLA pooled over Compose tasks."
    cells = paired_cells(episodes(exps.get("E2")), Arm("rft"), Arm("vla"))
    tasks = len({c[2] for c in cells})
    missing = _absent(exps, "E2", "paired RFT and VLA episodes")
    where = f"pooled over {tasks} Compose task{'s' if tasks != 1 else ''}"
    return _compare("Q1-compose", "Q1", statement, cells, ("RFT", "VLA"), ("E2",), where, missing)


def q1_scaling(exps: Mapping[str, Experiment]) -> Claim:
    """The paper: RFT with 10 rollouts matches or beats VLA-SFT with 50. A run with other sizes compares
    RFT at its smallest size against VLA-SFT at its largest (the paper's 10 and 50)."""
    records = episodes(exps.get("E3"))
    rft_sizes = sorted({r.size for r in records if r.arm == "rft"})
    sft_sizes = sorted({r.size for r in records if r.arm == "vla_sft"})
    lo_k = rft_sizes[0] if rft_sizes else 10
    hi_k = sft_sizes[-1] if sft_sizes else 50
    statement = (
        f"RFT with {lo_k} successful rollouts matches or beats VLA-SFT with {hi_k}, pooled over the settings"
        + (" (the paper: 10 and 50)." if (lo_k, hi_k) != (10, 50) else ".")
    )
    cells = paired_cells(records, Arm("rft", lo_k), Arm("vla_sft", hi_k))
    settings = sorted({f"{c[0]}/{c[1]}" for c in cells})
    missing = _absent(exps, "E3", f"paired RFT@{lo_k} and VLA-SFT@{hi_k} episodes")
    claim = _compare(
        "Q1-scaling",
        "Q1",
        statement,
        cells,
        (f"RFT@{lo_k}", f"VLA-SFT@{hi_k}"),
        ("E3",),
        f"pooled over {', '.join(settings)}",
        missing,
        margin=SCALING_MARGIN,
    )
    rule = f"A = RFT@{lo_k}, B = VLA-SFT@{hi_k} (the smallest and largest sizes run); " + claim.rule
    return dataclasses.replace(claim, rule=rule)


def q2_refusal(exps: Mapping[str, Experiment], a: str, b: str, statement: str, cid: str) -> Claim:
    cells = paired_cells(episodes(exps.get("E4")), Arm(a), Arm(b))
    missing = _absent(exps, "E4", f"paired {label(a)} and {label(b)} episodes")
    where = "all evaluation combinations"
    return _compare(cid, "Q2", statement, cells, (label(a), label(b)), ("E4",), where, missing)


def q2_fpr_at_alpha(exps: Mapping[str, Experiment]) -> Claim:
    exp = exps.get("E4")
    alpha = data.target_alpha(exp)
    statement = f"Conformal calibration controls harmful steering: empirical FPR ≤ α at α = {alpha:g}."
    rule = (
        f"per harmful evaluation combination (Δ̂ < 0), the fraction of its episodes CP steers; their mean "
        f"minus α with a one-sided 95 % upper bound: held if it is below the margin δ = {100 * FPR_MARGIN:g} "
        "pp, contradicted if the one-sided 95 % lower bound is above δ, else not resolved (the combination "
        "is the unit: its episodes share one label)"
    )
    rows = exp.series.get("test_examples", []) if exp is not None else []
    q_hat = exp.series.get("q_hat") if exp is not None else None
    harmful: dict[str, list[bool]] = {}
    if q_hat is not None:
        q = float(q_hat)
        for r in rows:
            if r["delta_hat"] < 0:
                harmful.setdefault(r["combo"], []).append(r["score"] >= q)
    if len(harmful) < 2:
        why = _absent(exps, "E4", "CP threshold with at least 2 harmful evaluation combinations")
        return _not_measured("Q2-fpr", "Q2", statement, why, rule, ("E4",))
    fractions = np.array([np.mean(v) for v in harmful.values()])
    d = paired_difference(fractions, np.full(fractions.size, alpha), level=LEVEL, sided="upper", seed=0)
    n_rows = sum(len(v) for v in harmful.values())
    evidence = (
        f"CP (q̂ = {float(q_hat):.4g}) steers {pct(float(fractions.mean()))} of harmful episodes, averaged over "
        f"{fractions.size} harmful combinations ({n_rows} episodes); FPR − α = {interval_text(d)}"
    )
    return Claim(
        "Q2-fpr", "Q2", statement, verdict(d, "less", FPR_MARGIN), evidence, rule, ("E4",), d, FPR_MARGIN
    )


def _spearman(x: list[float], y: list[float]) -> float:
    def ranks(v: list[float]) -> list[float]:
        # Ties share their average rank.
        return [sum(u < x for u in v) + (sum(u == x for u in v) - 1) / 2 for x in v]

    rx, ry = ranks(x), ranks(y)
    mx, my = sum(rx) / len(rx), sum(ry) / len(ry)
    num = sum((a - mx) * (b - my) for a, b in zip(rx, ry, strict=False))
    den = math.sqrt(sum((a - mx) ** 2 for a in rx) * sum((b - my) ** 2 for b in ry))
    return num / den if den else math.nan


def q2_tracks_alpha(exps: Mapping[str, Experiment]) -> Claim:
    statement = "Empirical FPR tracks the target α across the sweep (the reliability diagram)."
    rule = (
        "α sweep split by combination; per α the FPR ± its one-sided 95 % binomial margin over the harmful "
        f"combinations (vlasteer.stats.calibration) against α + δ (δ = {100 * FPR_MARGIN:g} pp): held if FPR "
        "rises with α (Spearman ρ ≥ 0.8) and every FPR + margin is at most α + δ; contradicted if ρ < 0.5 or "
        "some FPR − margin is above α + δ; else not resolved"
    )
    exp = exps.get("E4")
    points = [p for p in data.alpha_sweep(exp) if math.isfinite(p.fpr_mean) and math.isfinite(p.fpr_margin)]
    if len(points) < 3:
        why = _absent(exps, "E4", "grouped α sweep with at least 3 levels")
        return _not_measured("Q2-track", "Q2", statement, why, rule, ("E4",))
    rho = _spearman([p.alpha for p in points], [p.fpr_mean for p in points])
    above = [p for p in points if p.fpr_mean - p.fpr_margin > p.alpha + FPR_MARGIN]
    within = all(p.fpr_mean + p.fpr_margin <= p.alpha + FPR_MARGIN for p in points)
    if rho < 0.5 or above:
        decided = CONTRADICTED
    elif rho >= 0.8 and within:
        decided = HELD
    else:
        decided = NOT_RESOLVED
    text = ", ".join(f"α={p.alpha:.2f}: {pct(p.fpr_mean)} ± {pct(p.fpr_margin)}" for p in points)
    evidence = f"Spearman ρ = {rho:.2f}; FPR ± the one-sided 95 % margin: {text}"
    if above:
        evidence += "; above α + δ at α = " + ", ".join(f"{p.alpha:.2f}" for p in above)
    return Claim("Q2-track", "Q2", statement, decided, evidence, rule, ("E4",), margin=FPR_MARGIN)


VARIANT_NAMES = {
    "open_loop": "open-loop static rewrite",
    "phrase": "phrase-level",
    "trajectory": "trajectory-level",
}


def q3_ablation(exps: Mapping[str, Experiment], rival: str, statement: str, cid: str) -> Claim:
    exp = exps.get("E5")
    cells = paired_cells(episodes(exp), Arm("trajectory"), Arm(rival))
    distilled = data.ablation_kind(exp) == "distilled"
    how = (
        "each variant distilled into its own calibrated policy (CP), closed loop"
        if distilled
        else "each variant's ℓ* replayed open-loop (not distilled: run with --evaluate.ablation.distilled "
        "for the paper's calibrated closed-loop comparison)"
    )
    missing = _absent(exps, "E5", f"paired trajectory and {rival} episodes")
    claim = _compare(
        cid,
        "Q3",
        statement,
        cells,
        (VARIANT_NAMES["trajectory"], VARIANT_NAMES[rival]),
        ("E5",),
        how,
        missing,
    )
    if distilled and claim.verdict != NOT_MEASURED:
        refused = data.ablation_refusal(exp)
        if "trajectory" in refused and rival in refused:
            extra = f"; refusal {pct(refused['trajectory'].mean)} vs {pct(refused[rival].mean)}"
            claim = dataclasses.replace(claim, evidence=claim.evidence + extra)
    return claim


def q3_length(exps: Mapping[str, Experiment]) -> Claim:
    statement = "Steering shortens successful trajectories: RFT's are shorter than the VLA's (pooled)."
    cells = paired_cells(
        episodes(exps.get("E1")),
        Arm("vla"),
        Arm("rft"),
        value=lambda r, i: float(r.length[i]),
        keep=lambda ra, i, rb, j: ra.success[i] and rb.success[j],
    )
    missing = _absent(exps, "E1", "seeds where both RFT and the VLA succeeded")
    claim = _compare(
        "Q3-length",
        "Q3",
        statement,
        cells,
        ("VLA", "RFT"),
        ("E1", "E7"),
        "seeds where both succeeded (lengths in control steps)",
        missing,
        unit="steps",
    )
    rule = "lengths paired on the seeds where both RFT and the VLA succeeded; " + BEATS_RULE
    return dataclasses.replace(claim, rule=rule)


CLAIMS: tuple[Callable[[Mapping[str, Experiment]], Claim], ...] = (
    lambda e: q1_id_ood(e, "vla", ood=False),
    lambda e: q1_id_ood(e, "vla_sft", ood=False),
    lambda e: q1_id_ood(e, "vla", ood=True),
    lambda e: q1_id_ood(e, "vla_sft", ood=True),
    q1_scaling,
    q1_compose,
    lambda e: q2_refusal(
        e, "rft", "nr", "Refusal improves success: RFT (threshold 0) beats never refusing (NR).", "Q2-refusal"
    ),
    lambda e: q2_refusal(
        e,
        "cp",
        "rft",
        f"Conformalisation improves success further: CP (α = {data.target_alpha(e.get('E4')):g}) beats RFT.",
        "Q2-conformal",
    ),
    q2_fpr_at_alpha,
    q2_tracks_alpha,
    lambda e: q3_ablation(
        e, "open_loop", "Trajectory-level closed loop beats the open-loop static rewrite.", "Q3-open-loop"
    ),
    lambda e: q3_ablation(
        e, "phrase", "Trajectory-level closed loop beats phrase-level closed loop.", "Q3-phrase"
    ),
    q3_length,
)


def evaluate_claims(exps: Mapping[str, Experiment]) -> list[Claim]:
    """Every claim of the paper, decided on ``exps`` (id -> Experiment, as ``load_experiments`` gives)."""
    return [claim(exps) for claim in CLAIMS]
