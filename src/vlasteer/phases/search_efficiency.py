"""E8 on synthetic bandits: successive halving against adaptive best-arm allocation, the true best known.

``bench/search_efficiency.py`` is the command line; this module draws the problems, runs every method of
``methods()`` on the same pre-drawn outcomes (common random numbers) and computes the table and verdicts.
Each repetition draws a base success rate and the candidates' rates around it in one of ``SCENARIOS``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import replace
from typing import Any

import numpy as np
from tqdm import tqdm

from vlasteer.phases.best_arm import make_search
from vlasteer.phases.best_arm_config import BASE
from vlasteer.phases.best_arm_config import BestArmConfig

SCENARIOS = {
    # candidates spread widely around the base rate: many clearly bad rewrites, a few good ones
    "wide": 0.20,
    # candidates close together: the best is hard to tell from the runner-up
    "narrow": 0.12,
    # one clearly best rewrite among mediocre ones
    "clear": None,
}


@dataclass(frozen=True)
class BanditArgs:
    """E8: successive halving against adaptive best-arm allocation on synthetic bandits."""

    reps: int = 300
    """Seeded search problems per scenario."""
    candidates: int = 16
    """Candidates per search problem (the paper's N = 16)."""
    seed: int = 0
    """Seeds the problems and their rollout outcomes."""
    scenarios: tuple[str, ...] = ("wide", "narrow", "clear")
    """Which synthetic scenarios to run: wide, narrow, clear."""
    epsilon_good: float = 0.05
    """A choice within this success rate of the best counts as epsilon-good."""
    json: str | None = None
    """Write the table and the verdict as JSON here."""

    def __post_init__(self) -> None:
        if self.reps < 2:
            raise ValueError(f"reps must be at least 2 (standard errors), got {self.reps}")
        for s in self.scenarios:
            if s not in SCENARIOS:
                raise ValueError(f"unknown scenario {s!r}; choose from {', '.join(SCENARIOS)}")


def methods() -> dict[str, BestArmConfig]:
    sh = BestArmConfig()
    return {
        "successive_halving (paper: 25, top 8 +75)": sh,
        "successive_halving at half budget (12, top 8 +38)": replace(
            sh, initial_rollouts=12, extra_rollouts=38
        ),
        "lucb (half budget, default)": replace(sh, method="lucb"),
        "lucb (quarter budget)": replace(sh, method="lucb", budget=sh.sh_budget(16) // 4),
        "lucb (full budget)": replace(sh, method="lucb", budget=sh.sh_budget(16)),
        "lucb (half budget, 3 challengers x 5)": replace(sh, method="lucb", challengers=3),
        "elimination (half budget)": replace(sh, method="elimination"),
    }


def draw_problem(rng: np.random.Generator, scenario: str, n: int) -> tuple[np.ndarray, float]:
    """Candidate success rates (n,) and the base rate."""
    base = float(rng.uniform(0.2, 0.7))
    spread = SCENARIOS[scenario]
    if spread is None:
        means = np.clip(base + rng.uniform(-0.25, 0.1, size=n), 0.02, 0.98)
        means[rng.integers(n)] = min(0.98, base + 0.3)
    else:
        means = np.clip(base + rng.normal(0.0, spread, size=n), 0.02, 0.98)
    return means, base


def bandit_search(
    config: BestArmConfig, outcomes: np.ndarray, names: Sequence[str]
) -> tuple[int, int, float, int]:
    """(chosen index, candidate rollouts spent, Δ̂ of the chosen, rounds) for outcomes (n + 1, max)
    bool, row 0 = base. A round is one batch of pulls that must finish before the next is planned."""
    search = make_search(config, names)
    row = {BASE: 0, **{c: i + 1 for i, c in enumerate(names)}}
    while not search.done:
        for pull in search.ask():
            search.tell(pull.arm, outcomes[row[pull.arm], pull.first : pull.first + pull.count].tolist())
    best = search.best
    return names.index(best), search.spent, search.estimate(best).delta_hat, search.stage


def _mean_se(x: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(x, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size))


def e8_bandits(args: BanditArgs) -> tuple[list[dict[str, Any]], dict[str, dict[str, Any]]]:
    """E8's table rows (per scenario and method) and per-scenario verdicts for ``args``."""
    configs = methods()
    names = [f"c{i:02d}" for i in range(args.candidates)]
    max_pulls = max(c.sh_budget(args.candidates) for c in configs.values()) + BestArmConfig().base_rollouts
    rows, verdicts = [], {}
    for scenario in args.scenarios:
        rng = np.random.default_rng([args.seed, list(SCENARIOS).index(scenario)])
        per = {
            m: {"hit": [], "good": [], "regret": [], "spent": [], "bias": [], "rounds": []} for m in configs
        }
        for _ in tqdm(range(args.reps), desc=f"E8 {scenario}", file=sys.stderr, leave=False, mininterval=2.0):
            means, base = draw_problem(rng, scenario, args.candidates)
            p = np.concatenate([[base], means])
            outcomes = rng.random((p.size, max_pulls)) < p[:, None]
            best = float(means.max())
            for m, config in configs.items():
                i, spent, delta_hat, rounds = bandit_search(config, outcomes, names)
                per[m]["rounds"].append(float(rounds))
                per[m]["hit"].append(float(means[i] == best))
                per[m]["good"].append(float(means[i] >= best - args.epsilon_good))
                per[m]["regret"].append(best - float(means[i]))
                per[m]["spent"].append(float(spent))
                per[m]["bias"].append(delta_hat - (float(means[i]) - base))
        for m, v in per.items():
            row = {"scenario": scenario, "method": m}
            for key in ("spent", "rounds", "hit", "good", "regret", "bias"):
                row[key], row[f"{key}_se"] = _mean_se(v[key])
            rows.append(row)
        # the target: adaptive (half budget) vs the paper's schedule, paired over repetitions
        sh, ad = per["successive_halving (paper: 25, top 8 +75)"], per["lucb (half budget, default)"]
        d_hit = np.subtract(ad["hit"], sh["hit"])
        d_reg = np.subtract(ad["regret"], sh["regret"])
        verdicts[scenario] = {
            "rollout_ratio": float(np.mean(ad["spent"]) / np.mean(sh["spent"])),
            "hit_diff": _mean_se(d_hit),
            "regret_diff": _mean_se(d_reg),
            # "same quality": no worse than one paired standard error on both measures
            "met": bool(
                np.mean(ad["spent"]) <= 0.5 * np.mean(sh["spent"])
                and d_hit.mean() >= -_mean_se(d_hit)[1]
                and d_reg.mean() <= _mean_se(d_reg)[1]
            ),
        }
    return rows, verdicts


def format_e8(rows: Sequence[Mapping[str, Any]], verdicts: Mapping[str, Mapping[str, Any]]) -> str:
    """The bench's printed table and verdict lines."""
    lines = []
    header = f"{'scenario':8s} {'method':50s} {'rollouts':>9s} {'rounds':>7s} {'P(best)':>14s} {'P(eps-good)':>14s} {'regret':>16s} {'Δ̂ bias':>16s}"
    lines.append(header)
    lines.append("-" * len(header))
    for r in rows:
        lines.append(
            f"{r['scenario']:8s} {r['method']:50s} {r['spent']:9.0f} {r['rounds']:7.1f} "
            f"{r['hit']:7.3f}±{r['hit_se']:.3f} {r['good']:7.3f}±{r['good_se']:.3f} "
            f"{r['regret']:8.4f}±{r['regret_se']:.4f} {r['bias']:+8.4f}±{r['bias_se']:.4f}"
        )
    lines.append("")
    for scenario, v in verdicts.items():
        lines.append(
            f"{scenario:8s} lucb/SH rollouts = {v['rollout_ratio']:.2f}; "
            f"P(best) diff = {v['hit_diff'][0]:+.3f}±{v['hit_diff'][1]:.3f}; "
            f"regret diff = {v['regret_diff'][0]:+.4f}±{v['regret_diff'][1]:.4f}; "
            f"target (≤ half the rollouts, quality within 1 paired s.e.) {'MET' if v['met'] else 'NOT met'}"
        )
    return "\n".join(lines)
