"""E8 on the tabletop, the analysis: every search method replayed on the cached outcome pools.

Each repetition draws a random order of every arm's pool and runs each method of ``methods`` on it
(common random numbers across methods); ``analyse`` scores the choices against the truth pools, and
``fresh_draw_check`` repeats the comparison on simulated fresh draws. ``e8_tabletop`` is the whole
experiment behind ``bench/search_efficiency_tabletop.py``: pools built or read, then the analysis.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import replace
from typing import Any

import numpy as np

from vlasteer.errors import VlasteerError
from vlasteer.phases.best_arm import make_search
from vlasteer.phases.best_arm_config import BASE
from vlasteer.phases.best_arm_config import BestArmConfig
from vlasteer.phases.search_pools import Backends
from vlasteer.phases.search_pools import PoolCache
from vlasteer.phases.search_pools import Problem
from vlasteer.phases.search_pools import TabletopSearchArgs
from vlasteer.phases.search_pools import build_pools
from vlasteer.phases.search_pools import make_problems
from vlasteer.phases.search_pools import pool_key

SH_PAPER = "successive_halving (paper: 25, top G +75)"


def _sh_keep(n_arms: int, keep: int, of: int) -> int:
    """G scaled from the preset's (keep of ``of`` arms) to ``n_arms``; at least 1, at most n_arms."""
    return int(min(n_arms, max(1, round(keep * n_arms / of))))


def methods(n_arms: int, deltas: Sequence[float]) -> dict[str, BestArmConfig]:
    """The compared allocations for ``n_arms`` candidates (seed included)."""
    paper = BestArmConfig(keep_top=_sh_keep(n_arms, 8, 17))  # the paper: 8 of 16 rewrites + the seed
    demo = BestArmConfig(
        initial_rollouts=8, keep_top=_sh_keep(n_arms, 3, 7), extra_rollouts=12, base_rollouts=24
    )
    out = {
        f"successive_halving (demo: 8, top {demo.keep_top} +12)": demo,
        SH_PAPER.replace("top G", f"top {paper.keep_top}"): paper,
        f"successive_halving at half budget (12, top {paper.keep_top} +38)": replace(
            paper, initial_rollouts=12, extra_rollouts=38
        ),
    }
    for d in deltas:
        out[f"lucb (half budget, delta={d:g})"] = replace(paper, method="lucb", delta=d)
    for d in deltas:
        out[f"elimination (half budget, delta={d:g})"] = replace(paper, method="elimination", delta=d)
    out["lucb (quarter budget, delta=0.1)"] = replace(
        paper, method="lucb", delta=0.1, budget=paper.sh_budget(n_arms) // 4
    )
    return out


def paper_sh_name(configs: Mapping[str, BestArmConfig]) -> str:
    return next(m for m in configs if m.startswith("successive_halving (paper"))


def replay_search(
    config: BestArmConfig, names: Sequence[str], cand: np.ndarray, base: np.ndarray
) -> tuple[int, int, float, int]:
    """Run one search where rollout i of candidate a is ``cand[a, i]`` and base rollout i is ``base[i]``.

    Returns (chosen index, candidate rollouts spent, Δ̂ of the chosen, rounds). Raises if the search
    asks for more rollouts of an arm than its pool holds (the comparison would otherwise be biased)."""
    search = make_search(config, names)
    row = {c: i for i, c in enumerate(names)}
    while not search.done:
        for pull in search.ask():
            pool = base if pull.arm == BASE else cand[row[pull.arm]]
            end = pull.first + pull.count
            if end > pool.size:
                raise VlasteerError(
                    f"{config.method} asked for rollout {end - 1} of {pull.arm!r} but the pools hold {pool.size} per "
                    "arm; raise --pool-rollouts (a rebuild rolls out only the missing arms) or lower the budget."
                )
            search.tell(pull.arm, pool[pull.first : end].tolist())
    best = search.best
    return row[best], search.spent, search.estimate(best).delta_hat, search.stage


@dataclass(frozen=True)
class Truth:
    """Per-arm truth-pool estimates of one problem."""

    means: np.ndarray
    """(A,) candidate success rates."""
    ses: np.ndarray
    """(A,) their standard errors."""
    base_mean: float
    base_se: float
    best: int
    runner_up: int
    gap: float
    gap_se: float
    """Paired s.e. of best − runner-up (candidates share truth seeds)."""

    @property
    def separated(self) -> bool:
        return bool(self.gap > 2 * self.gap_se)


def truth_of(truth: np.ndarray, truth_base: np.ndarray) -> Truth:
    """``truth`` (A, K) bool candidate truth pools; ``truth_base`` (Kb,) bool."""
    t = np.asarray(truth, dtype=np.float64)
    means = t.mean(axis=1)
    ses = t.std(axis=1, ddof=1) / math.sqrt(t.shape[1])
    order = np.argsort(-means, kind="stable")
    best, second = int(order[0]), int(order[1]) if len(order) > 1 else int(order[0])
    diff = t[best] - t[second]
    b = np.asarray(truth_base, dtype=np.float64)
    return Truth(
        means=means,
        ses=ses,
        base_mean=float(b.mean()),
        base_se=float(b.std(ddof=1) / math.sqrt(b.size)),
        best=best,
        runner_up=second,
        gap=float(diff.mean()),
        gap_se=float(diff.std(ddof=1) / math.sqrt(diff.size)) if len(order) > 1 else 0.0,
    )


METRICS = ("spent", "rounds", "hit", "good", "regret", "bias")


def repeated_searches(
    configs: Mapping[str, BestArmConfig],
    names: Sequence[str],
    pool: np.ndarray,
    base_pool: np.ndarray,
    truth: Truth,
    *,
    reps: int,
    seed: int,
    paired_arms: bool = True,
    epsilon_good: float = 0.05,
) -> dict[str, dict[str, np.ndarray]]:
    """Per method, (reps,) arrays of each metric in ``METRICS``.

    ``pool`` (A, K) bool: the search pool of each candidate (row order = ``names``); ``base_pool`` (Kb,)
    bool. Repetition r draws pool orders from ``default_rng([seed, r])`` and every method sees them."""
    pool = np.asarray(pool, dtype=bool)
    base_pool = np.asarray(base_pool, dtype=bool)
    if pool.shape[0] != len(names):
        raise ValueError(f"pool has {pool.shape[0]} rows for {len(names)} candidates")
    best = float(truth.means.max())
    out = {m: {k: np.empty(reps) for k in METRICS} for m in configs}
    for r in range(reps):
        rng = np.random.default_rng([seed, r])
        if paired_arms:
            cand = pool[:, rng.permutation(pool.shape[1])]
        else:
            cand = np.stack([row[rng.permutation(row.size)] for row in pool])
        base = base_pool[rng.permutation(base_pool.size)]
        for m, config in configs.items():
            i, spent, delta_hat, rounds = replay_search(replace(config, seed=r), names, cand, base)
            chosen = float(truth.means[i])
            v = out[m]
            v["spent"][r] = spent
            v["rounds"][r] = rounds
            v["hit"][r] = float(chosen >= best - 1e-12)  # arms tied with the truth's best all count
            v["good"][r] = float(chosen >= best - epsilon_good - 1e-12)
            v["regret"][r] = best - chosen
            v["bias"][r] = delta_hat - (chosen - truth.base_mean)
    return out


def mean_se(x: np.ndarray) -> tuple[float, float]:
    a = np.asarray(x, dtype=np.float64)
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size))


def pooled(stats: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """Mean over problems of per-problem (mean, se), with the s.e. of that mean (problems independent)."""
    means = [m for m, _ in stats]
    return float(np.mean(means)), float(math.sqrt(sum(s * s for _, s in stats)) / len(stats))


def summarise(
    per_problem: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
    configs: Mapping[str, BestArmConfig],
    *,
    main_measure: str,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Table rows (per problem, then pooled as problem "all") and the verdict of each adaptive method
    against the paper's successive halving, from paired per-repetition differences."""
    rows = []
    for pid, per in per_problem.items():
        for m, v in per.items():
            row: dict[str, Any] = {"problem": pid, "method": m, "family": configs[m].method}
            for k in METRICS:
                row[k], row[f"{k}_se"] = mean_se(v[k])
            rows.append(row)
    for m in configs:
        row = {"problem": "all", "method": m, "family": configs[m].method}
        for k in METRICS:
            row[k], row[f"{k}_se"] = pooled([mean_se(per[m][k]) for per in per_problem.values()])
        rows.append(row)
    sh = paper_sh_name(configs)
    verdicts = {}
    for m, config in configs.items():
        if config.method == "successive_halving":
            continue
        diffs = {
            k: pooled([mean_se(per[m][k] - per[sh][k]) for per in per_problem.values()])
            for k in ("hit", "good", "regret")
        }
        spent = float(np.mean([per[m]["spent"].mean() for per in per_problem.values()]))
        spent_sh = float(np.mean([per[sh]["spent"].mean() for per in per_problem.values()]))
        q, q_se = diffs[main_measure]
        reg, reg_se = diffs["regret"]
        verdicts[m] = {
            "against": sh,
            "rollout_ratio": spent / spent_sh,
            "hit_diff": diffs["hit"],
            "good_diff": diffs["good"],
            "regret_diff": diffs["regret"],
            "main_measure": main_measure,
            # "same quality": no worse than one paired standard error on the main measure and on regret
            "met": bool(spent <= 0.5 * spent_sh and q >= -q_se and reg <= reg_se),
        }
    return rows, verdicts


def analyse(
    args: TabletopSearchArgs,
    problems: Sequence[Problem],
    cache: PoolCache,
    progress: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Truth per problem, the repeated searches, the table and the verdicts (everything the JSON holds)."""
    n_arms = args.candidates + 1
    configs = methods(n_arms, args.deltas)
    per_problem, truths, problem_rows = {}, {}, []
    for p in problems:
        names = p.names
        pool = np.stack([cache.get(pool_key(p, a, "pool"), args.pool_rollouts) for a in names])
        truth = truth_of(
            np.stack([cache.get(pool_key(p, a, "truth"), args.truth_rollouts) for a in names]),
            cache.get(pool_key(p, BASE, "truth"), args.truth_rollouts),
        )
        base_pool = cache.get(pool_key(p, BASE, "pool"), args.pool_rollouts)
        t0 = time.perf_counter()
        per_problem[p.id] = repeated_searches(
            configs,
            names,
            pool,
            base_pool,
            truth,
            reps=args.reps,
            seed=args.seed,
            paired_arms=args.paired_arms,
            epsilon_good=args.epsilon_good,
        )
        progress(
            f"{p.id}: {args.reps} repetitions x {len(configs)} methods in {time.perf_counter() - t0:.0f} s"
        )
        truths[p.id] = truth
        problem_rows.append(
            {
                "problem": p.id,
                "task": p.task,
                "context": f"{p.condition}/{p.perturbation}",
                "arms": {a: list(s) for a, s in p.arms},
                "pool_mean": {a: float(pool[i].mean()) for i, a in enumerate(names)}
                | {"base": float(base_pool.mean())},
                "truth": {
                    a: {"mean": float(truth.means[i]), "se": float(truth.ses[i])} for i, a in enumerate(names)
                },
                "truth_base": {"mean": truth.base_mean, "se": truth.base_se},
                "true_best": names[truth.best],
                "tied_best": [a for i, a in enumerate(names) if truth.means[i] >= truth.means.max() - 1e-12],
                "runner_up": names[truth.runner_up],
                "gap": truth.gap,
                "gap_se": truth.gap_se,
                "separated": truth.separated,
                "true_best_delta": float(truth.means[truth.best]) - truth.base_mean,
                "within_eps_of_best": [
                    a
                    for i, a in enumerate(names)
                    if truth.means[i] >= truth.means.max() - args.epsilon_good - 1e-12
                ],
            }
        )
    main_measure = "hit" if all(t.separated for t in truths.values()) else "good"
    rows, verdicts = summarise(per_problem, configs, main_measure=main_measure)
    return {"problems": problem_rows, "rows": rows, "verdicts": verdicts, "main_measure": main_measure}


def fresh_draw_check(
    args: TabletopSearchArgs, problems: Sequence[Problem], cache: PoolCache
) -> dict[str, Any]:
    """The same comparison on simulated fresh rollouts: arm a's outcomes are Bernoulli(r_a), r_a its
    measured rate over the search and truth pools, and the truth is r itself. It removes the reuse of
    one finite pool across repetitions, at the price of independent arms (no shared initial states)."""
    configs = methods(args.candidates + 1, args.deltas)
    per_problem = {}
    for p in problems:
        both = [
            np.concatenate(
                [
                    cache.get(pool_key(p, a, "pool"), args.pool_rollouts),
                    cache.get(pool_key(p, a, "truth"), args.truth_rollouts),
                ]
            )
            for a in (*p.names, BASE)
        ]
        rates = np.array([b.mean() for b in both])
        rng = np.random.default_rng([args.seed, 99, p.index])
        sim = rng.random((rates.size, args.fresh_draw)) < rates[:, None]
        order = np.argsort(-rates[:-1], kind="stable")
        truth = Truth(
            means=rates[:-1],
            ses=np.zeros(rates.size - 1),
            base_mean=float(rates[-1]),
            base_se=0.0,
            best=int(order[0]),
            runner_up=int(order[1]),
            gap=float(rates[order[0]] - rates[order[1]]),
            gap_se=0.0,
        )
        per_problem[p.id] = repeated_searches(
            configs,
            p.names,
            sim[:-1],
            sim[-1],
            truth,
            reps=args.reps,
            seed=args.seed + 1,
            paired_arms=False,
            epsilon_good=args.epsilon_good,
        )
    rows, verdicts = summarise(per_problem, configs, main_measure="good")
    return {"pool_size": args.fresh_draw, "rows": rows, "verdicts": verdicts}


def e8_tabletop(args: TabletopSearchArgs, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """The experiment: problems, pools (built unless ``analysis_only``), the analysis and, with
    ``fresh_draw``, the fresh-draw check; returns what the bench's JSON holds besides ``args``."""
    cache = PoolCache(args.pools)
    backends = Backends(args)
    t0 = time.perf_counter()
    problems = make_problems(args, cache, backends.get)
    sizes = {"pool": args.pool_rollouts, "truth": args.truth_rollouts}
    missing = [
        pool_key(p, a, k)
        for p in problems
        for a in (*p.names, BASE)
        for k, n in sizes.items()
        if not cache.has(pool_key(p, a, k), n)
    ]
    build = {"groups": 0, "episodes": 0, "seconds": 0.0, "episodes_per_s": None}
    if missing and not args.analysis_only:
        build = build_pools(problems, cache, *backends.get(), sizes=sizes, rng_seed=args.seed)
        if build["episodes"]:
            progress(
                f"built {build['groups']} pools: {build['episodes']} episodes in {build['seconds']:.0f} s "
                f"({build['episodes_per_s']:.2f} episodes/s)"
            )
    builds = cache.meta.get("builds", [])
    if builds:
        episodes, seconds = sum(b["episodes"] for b in builds), sum(b["seconds"] for b in builds)
        build["all_builds"] = {"episodes": episodes, "seconds": seconds, "episodes_per_s": episodes / seconds}
    result = analyse(args, problems, cache, progress=progress)
    if args.fresh_draw:
        result["fresh_draw"] = fresh_draw_check(args, problems, cache)
    return {**result, "pool_build": build, "elapsed_s": time.perf_counter() - t0}


def e8_tabletop_record(args: TabletopSearchArgs, result: Mapping[str, Any]) -> dict[str, Any]:
    """The bench's JSON (``docs/results/search_efficiency_tabletop.json``, read by the report) for ``result``."""
    return {
        "experiment": "E8",
        "setting": "tabletop",
        "args": args,
        **result,
        "note": (
            "real tabletop rollouts with the built-in VLA; searches replayed on cached outcome pools with common "
            "random numbers across methods; truth from a disjoint truth pool per arm; s.e. over repetitions "
            "exclude the truth pool's own uncertainty"
        ),
    }
