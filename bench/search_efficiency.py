"""Experiment E8 on synthetic bandits: rollouts spent against how often the true best is chosen.

Usage:
    OMP_NUM_THREADS=1 .venv/bin/python bench/search_efficiency.py --reps 300 --json docs/results/search_efficiency.json

Each repetition draws one search problem: a base success rate and 16 candidate success rates
around it (the paper's N = 16 perturbations), in one of three scenarios. Every method then
searches the *same* problem with the *same* pre-drawn rollout outcomes (rollout i of arm a is
outcome[a, i], so the methods are compared on common random numbers, as seeded episodes would
be). Because the bandit is synthetic the true best is known exactly; on the tabletop the same
comparison uses a many-rollout estimate of the truth instead.

Reported per method and scenario: candidate rollouts spent, sequential rounds (batches that must
finish before the next is planned: wall-clock on a parallel executor), P(true best chosen), P(chosen is
within 0.05 of the best), mean simple regret (best mean − chosen mean), and the winner's-curse
bias of the chosen candidate's Δ̂ (Δ̂ − Δ), each with its standard error over repetitions. The
target from issue 6 is the adaptive method matching successive halving's selection quality with
at most half of its rollouts; the summary states whether it did, from paired differences.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.phases.best_arm import BASE
from vlasteer.phases.best_arm import BestArmConfig
from vlasteer.phases.best_arm import make_search

SCENARIOS = {
    # candidates spread widely around the base rate: many clearly bad rewrites, a few good ones
    "wide": 0.20,
    # candidates close together: the best is hard to tell from the runner-up
    "narrow": 0.12,
    # one clearly best rewrite among mediocre ones
    "clear": None,
}


@dataclass(frozen=True)
class Args:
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


def run_search(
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


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(Args, argv, prog="bench/search_efficiency.py", description=__doc__.split("\n\n")[0])
    configs = methods()
    names = [f"c{i:02d}" for i in range(args.candidates)]
    max_pulls = max(c.sh_budget(args.candidates) for c in configs.values()) + BestArmConfig().base_rollouts
    rows, verdicts = [], {}
    t0 = time.perf_counter()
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
                i, spent, delta_hat, rounds = run_search(config, outcomes, names)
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
    elapsed = time.perf_counter() - t0

    header = f"{'scenario':8s} {'method':50s} {'rollouts':>9s} {'rounds':>7s} {'P(best)':>14s} {'P(eps-good)':>14s} {'regret':>16s} {'Δ̂ bias':>16s}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['scenario']:8s} {r['method']:50s} {r['spent']:9.0f} {r['rounds']:7.1f} "
            f"{r['hit']:7.3f}±{r['hit_se']:.3f} {r['good']:7.3f}±{r['good_se']:.3f} "
            f"{r['regret']:8.4f}±{r['regret_se']:.4f} {r['bias']:+8.4f}±{r['bias_se']:.4f}"
        )
    print()
    for scenario, v in verdicts.items():
        print(
            f"{scenario:8s} lucb/SH rollouts = {v['rollout_ratio']:.2f}; "
            f"P(best) diff = {v['hit_diff'][0]:+.3f}±{v['hit_diff'][1]:.3f}; "
            f"regret diff = {v['regret_diff'][0]:+.4f}±{v['regret_diff'][1]:.4f}; "
            f"target (≤ half the rollouts, quality within 1 paired s.e.) {'MET' if v['met'] else 'NOT met'}"
        )
    print(f"\n{args.reps} repetitions per scenario, {elapsed:.0f} s (shared 2-core machine).")
    if args.json:
        write_json(
            args.json,
            {
                "experiment": "E8",
                "args": args,
                "rows": rows,
                "verdicts": verdicts,
                "elapsed_s": elapsed,
                "note": "synthetic Bernoulli bandits; common random numbers across methods; true means known",
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
