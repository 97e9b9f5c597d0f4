"""The paper's claims, each decided from this run's numbers by a stated rule.

A claim is "held", "did not hold" or "not measured". Differences use standard errors: "A beats B"
holds only when mean(A) - mean(B) exceeds one standard error of the difference,
se = sqrt(se_A^2 + se_B^2) (treating the two estimates as independent, which is conservative when
they share seeds). "A is at least B" holds unless A falls short of B by more than that one s.e.
Nothing here knows the expected answer: flip the numbers and the verdict flips.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from collections.abc import Mapping
from dataclasses import dataclass

import vlasteer.report.data as data
from vlasteer.results import Cell
from vlasteer.results import Experiment

HELD = "held"
NOT_HELD = "did not hold"
NOT_MEASURED = "not measured"

BEATS_RULE = "held if mean(A) − mean(B) > 1 s.e. of the difference, s.e. = √(s.e.A² + s.e.B²)"
AT_LEAST_RULE = "held unless mean(A) falls below mean(B) by more than 1 s.e. of the difference"


@dataclass(frozen=True)
class Claim:
    id: str
    question: str
    """"Q1", "Q2" or "Q3"."""
    statement: str
    verdict: str
    evidence: str
    """The numbers the verdict rests on, in words."""
    rule: str
    experiments: tuple[str, ...]


def pct(cell: Cell | float | None) -> str:
    if cell is None:
        return "n/a"
    if isinstance(cell, Cell):
        return f"{100 * cell.mean:.1f} ± {100 * cell.se:.1f}%"
    return f"{100 * cell:.1f}%"


@dataclass(frozen=True)
class Comparison:
    a: Cell
    b: Cell

    @property
    def diff(self) -> float:
        return self.a.mean - self.b.mean

    @property
    def se(self) -> float:
        return math.hypot(self.a.se, self.b.se)

    def beats(self) -> bool:
        return self.diff > self.se

    def at_least(self) -> bool:
        return self.diff >= -self.se

    def signal(self) -> str:
        """Plain words for how the difference compares with its standard error."""
        if self.diff > self.se:
            return "A ahead by more than 1 s.e."
        if self.diff < -self.se:
            return "B ahead by more than 1 s.e."
        return "within 1 s.e.: no difference resolved at this sample size"

    def words(self, name_a: str, name_b: str, percent: bool = True) -> str:
        signal = self.signal().replace("A ahead", f"{name_a} ahead").replace("B ahead", f"{name_b} ahead")
        if percent:
            return (
                f"{name_a} {pct(self.a)} vs {name_b} {pct(self.b)} "
                f"(difference {100 * self.diff:+.1f} pp, s.e. {100 * self.se:.1f} pp; {signal})"
            )
        return (
            f"{name_a} {self.a.mean:.1f} ± {self.a.se:.1f} vs {name_b} {self.b.mean:.1f} ± {self.b.se:.1f} "
            f"(difference {self.diff:+.1f}, s.e. {self.se:.1f}; {signal})"
        )


def _all_hold(checks: list[tuple[bool, str]]) -> tuple[str, str]:
    if not checks:
        return NOT_MEASURED, ""
    verdict = HELD if all(ok for ok, _ in checks) else NOT_HELD
    return verdict, "; ".join(text + ("" if ok else " ✗") for ok, text in checks)


def _missing(eid: str, what: str) -> str:
    return f"{eid} has no {what} in this run."


def q1_id_ood(exps: Mapping[str, Experiment], rival: str, ood: bool) -> Claim:
    where = "out of distribution" if ood else "in distribution"
    cid = f"Q1-{'ood' if ood else 'id'}-{rival.lower()}"
    statement = f"RFT beats {rival} {where} (ID = the LFP's training scene, pooled over conditions)."
    exp = exps.get("E1")
    grid = data.success_grid(exp)
    ids = data.id_conditions(exp, grid.inner)
    # Only conditions where both were measured, so the pooled numbers compare the same episodes' settings.
    conds = [
        c
        for c in grid.inner
        if (c not in ids) == ood and not data.is_pooled(c) and grid.get("RFT", c) and grid.get(rival, c)
    ]
    rft = data.pool(grid.get("RFT", c) for c in conds)
    other = data.pool(grid.get(rival, c) for c in conds)
    if rft is None or other is None:
        if exp is None:
            evidence = "E1 was not run."
        elif rival not in grid.cells:
            evidence = f"E1 has no {rival} column in this run (see its notes)."
        else:
            evidence = _missing("E1", f"{where} conditions with both RFT and {rival}")
        return Claim(cid, "Q1", statement, NOT_MEASURED, evidence, BEATS_RULE, ("E1",))
    cmp = Comparison(rft, other)
    evidence = f"pooled over {', '.join(conds)}: " + cmp.words("RFT", rival)
    return Claim(cid, "Q1", statement, HELD if cmp.beats() else NOT_HELD, evidence, BEATS_RULE, ("E1",))


def q1_compose(exps: Mapping[str, Experiment]) -> Claim:
    statement = "RFT steers the VLA in unseen Compose tasks: it beats the VLA pooled over Compose tasks."
    exp = exps.get("E2")
    grid = data.success_grid(exp)
    rft, vla = data.pool(grid.cells.get("RFT", {}).values()), data.pool(grid.cells.get("VLA", {}).values())
    if rft is None or vla is None:
        return Claim(
            "Q1-compose",
            "Q1",
            statement,
            NOT_MEASURED,
            "E2 was not run." if exp is None else _missing("E2", "RFT and VLA cells"),
            BEATS_RULE,
            ("E2",),
        )
    cmp = Comparison(rft, vla)
    tasks = len(grid.cells.get("RFT", {}))
    plural = "task" if tasks == 1 else "tasks"
    return Claim(
        "Q1-compose",
        "Q1",
        statement,
        HELD if cmp.beats() else NOT_HELD,
        f"pooled over {tasks} Compose {plural}: " + cmp.words("RFT", "VLA"),
        BEATS_RULE,
        ("E2",),
    )


def q1_scaling(exps: Mapping[str, Experiment]) -> Claim:
    """The paper: RFT with 10 rollouts matches or beats VLA-SFT with 50. A run with other sizes compares
    RFT at its smallest size against VLA-SFT at its largest (the paper's 10 and 50)."""
    exp = exps.get("E3")
    curves = data.scaling(exp)
    rft, sft = curves.get("RFT", {}), curves.get("VLA-SFT", {})
    rft_sizes = sorted({k for by in rft.values() for k in by})
    sft_sizes = sorted({k for by in sft.values() for k in by})
    lo_k = rft_sizes[0] if rft_sizes else 10
    hi_k = sft_sizes[-1] if sft_sizes else 50
    statement = (
        f"RFT with {lo_k} successful rollouts matches or beats VLA-SFT with {hi_k}, in every setting"
        + (" (the paper: 10 and 50)." if (lo_k, hi_k) != (10, 50) else ".")
    )
    checks = []
    for setting in rft:
        if data.is_pooled(setting):
            continue
        lo, hi = rft[setting].get(lo_k), sft.get(setting, {}).get(hi_k)
        if lo is not None and hi is not None:
            cmp = Comparison(lo, hi)
            checks.append((cmp.at_least(), f"{setting}: " + cmp.words(f"RFT@{lo_k}", f"VLA-SFT@{hi_k}")))
    verdict, evidence = _all_hold(checks)
    if not checks:
        evidence = (
            "E3 was not run." if exp is None else _missing("E3", f"RFT@{lo_k} and VLA-SFT@{hi_k} points")
        )
    return Claim(
        "Q1-scaling",
        "Q1",
        statement,
        verdict,
        evidence,
        f"A = RFT@{lo_k}, B = VLA-SFT@{hi_k} (the smallest and largest sizes run); " + AT_LEAST_RULE,
        ("E3",),
    )


def q2_refusal(exps: Mapping[str, Experiment], a: str, b: str, statement: str, cid: str) -> Claim:
    exp = exps.get("E4")
    success = data.refusal_success(exp)
    if a not in success or b not in success:
        evidence = "E4 was not run." if exp is None else _missing("E4", f"{a} and {b} success")
        return Claim(cid, "Q2", statement, NOT_MEASURED, evidence, BEATS_RULE, ("E4",))
    cmp = Comparison(success[a], success[b])
    return Claim(
        cid, "Q2", statement, HELD if cmp.beats() else NOT_HELD, cmp.words(a, b), BEATS_RULE, ("E4",)
    )


def q2_fpr_at_alpha(exps: Mapping[str, Experiment]) -> Claim:
    exp = exps.get("E4")
    alpha = data.target_alpha(exp)
    statement = f"Conformal calibration controls harmful steering: empirical FPR ≤ α at α = {alpha:g}."
    rule = "held if the empirical FPR at α is at most α + 1 s.e. (the guarantee is on the expected FPR)"
    point = next((p for p in data.alpha_sweep(exp) if abs(p.alpha - alpha) < 1e-9), None)
    if point is not None and math.isfinite(point.fpr_mean):
        se = point.fpr_se if math.isfinite(point.fpr_se) else 0.0
        ok = point.fpr_mean <= alpha + se
        evidence = (
            f"α sweep at α = {alpha:g}: empirical FPR {pct(point.fpr_mean)} ± {100 * se:.1f} "
            f"(mean ± s.e. over {point.n_splits or '?'} splits)"
        )
    else:
        rates = data.confusion(exp).get("CP", {})
        fpr = rates.get("fpr", math.nan)
        if not math.isfinite(fpr):
            evidence = "E4 was not run." if exp is None else _missing("E4", "α sweep or CP confusion matrix")
            return Claim("Q2-fpr", "Q2", statement, NOT_MEASURED, evidence, rule, ("E4",))
        harmful = rates.get("n_harmful", 0)
        se = math.sqrt(fpr * (1 - fpr) / harmful) if harmful else 0.0
        ok = fpr <= alpha + se
        evidence = f"CP confusion matrix: FPR {pct(fpr)}" + (
            f" ± {100 * se:.1f} (binomial s.e. over {int(harmful)} harmful episodes)" if harmful else ""
        )
    rft_fpr = data.confusion(exp).get("RFT", {}).get("fpr")
    if rft_fpr is not None and math.isfinite(rft_fpr):
        evidence += f"; uncalibrated RFT (threshold 0) FPR {pct(rft_fpr)}"
    return Claim("Q2-fpr", "Q2", statement, HELD if ok else NOT_HELD, evidence, rule, ("E4",))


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
        "held if FPR rises with α (Spearman ρ ≥ 0.8) and no point lies above the diagonal by more than "
        "1 s.e. + 0.02"
    )
    exp = exps.get("E4")
    points = [p for p in data.alpha_sweep(exp) if math.isfinite(p.fpr_mean)]
    if len(points) < 3:
        evidence = "E4 was not run." if exp is None else _missing("E4", "α sweep with at least 3 levels")
        return Claim("Q2-track", "Q2", statement, NOT_MEASURED, evidence, rule, ("E4",))
    rho = _spearman([p.alpha for p in points], [p.fpr_mean for p in points])
    over = [p for p in points if p.fpr_mean > p.alpha + (p.fpr_se if math.isfinite(p.fpr_se) else 0.0) + 0.02]
    ok = rho >= 0.8 and not over
    text = ", ".join(f"α={p.alpha:.2f}: {100 * p.fpr_mean:.1f}%" for p in points)
    evidence = f"Spearman ρ = {rho:.2f}; {text}"
    if over:
        evidence += "; above the diagonal at α = " + ", ".join(f"{p.alpha:.2f}" for p in over)
    return Claim("Q2-track", "Q2", statement, HELD if ok else NOT_HELD, evidence, rule, ("E4",))


def q3_ablation(exps: Mapping[str, Experiment], rival: str, statement: str, cid: str) -> Claim:
    exp = exps.get("E5")
    cells = data.ablation(exp)
    names = {
        "open_loop": "open-loop static rewrite",
        "phrase": "phrase-level",
        "trajectory": "trajectory-level",
    }
    if "trajectory" not in cells or rival not in cells:
        evidence = "E5 was not run." if exp is None else _missing("E5", f"trajectory and {rival} success")
        return Claim(cid, "Q3", statement, NOT_MEASURED, evidence, BEATS_RULE, ("E5",))
    cmp = Comparison(cells["trajectory"], cells[rival])
    evidence = cmp.words(names["trajectory"], names[rival])
    if data.ablation_kind(exp) == "distilled":
        evidence += "; each variant distilled into its own calibrated policy (CP), closed loop"
        refused = data.ablation_refusal(exp)
        if "trajectory" in refused and rival in refused:
            evidence += f"; refusal {pct(refused['trajectory'].mean)} vs {pct(refused[rival].mean)}"
    else:
        evidence += (
            "; each variant's ℓ* replayed open-loop (not distilled: run with --evaluate.ablation.distilled "
            "for the paper's calibrated closed-loop comparison)"
        )
    return Claim(cid, "Q3", statement, HELD if cmp.beats() else NOT_HELD, evidence, BEATS_RULE, ("E5",))


def q3_length(exps: Mapping[str, Experiment]) -> Claim:
    statement = "Steering shortens successful trajectories: RFT's are shorter than the VLA's (pooled)."
    rule = "held if mean(VLA) − mean(RFT) > 1 s.e. of the difference (lengths in control steps)"
    exp = exps.get("E7")
    grid = data.length_grid(exp)
    tasks = [t for t in grid.cells.get("RFT", {}) if t in grid.cells.get("VLA", {}) and not data.is_pooled(t)]
    rft = data.pool(grid.get("RFT", t) for t in tasks)
    vla = data.pool(grid.get("VLA", t) for t in tasks)
    if rft is None or vla is None:
        evidence = "E7 was not run." if exp is None else _missing("E7", "RFT and VLA lengths")
        return Claim("Q3-length", "Q3", statement, NOT_MEASURED, evidence, rule, ("E7",))
    cmp = Comparison(vla, rft)
    per_task = ", ".join(
        f"{t} {100 * (grid.get('RFT', t).mean / grid.get('VLA', t).mean - 1):+.0f}%" for t in tasks
    )
    evidence = f"pooled over {', '.join(tasks)}: " + cmp.words("VLA", "RFT", percent=False)
    evidence += f"; RFT vs VLA: {per_task}"
    return Claim("Q3-length", "Q3", statement, HELD if cmp.beats() else NOT_HELD, evidence, rule, ("E7",))


CLAIMS: tuple[Callable[[Mapping[str, Experiment]], Claim], ...] = (
    lambda e: q1_id_ood(e, "VLA", ood=False),
    lambda e: q1_id_ood(e, "VLA-SFT", ood=False),
    lambda e: q1_id_ood(e, "VLA", ood=True),
    lambda e: q1_id_ood(e, "VLA-SFT", ood=True),
    q1_scaling,
    q1_compose,
    lambda e: q2_refusal(
        e, "RFT", "NR", "Refusal improves success: RFT (threshold 0) beats never refusing (NR).", "Q2-refusal"
    ),
    lambda e: q2_refusal(
        e,
        "CP",
        "RFT",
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
