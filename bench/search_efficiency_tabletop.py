"""Experiment E8 on the tabletop: successive halving against adaptive best-arm search on real rollouts.

Usage:
    # build the outcome pools (resumable: a rerun rolls out only the candidates not yet cached), then analyse
    OMP_NUM_THREADS=1 nice -n 5 .venv/bin/python bench/search_efficiency_tabletop.py \
        --pools runs/e8_tabletop/pools.npz --json docs/results/search_efficiency_tabletop.json \
        --plot docs/results/search_efficiency_tabletop.png
    # re-run only the analysis on cached pools (instant; fails if a pool is missing)
    ... --analysis-only
    # the paper's N = 16 rewrites (needs larger pools: see the pool check below)
    ... --candidates 16 --pool-rollouts 250

Problems. Each problem is one (task, context) of the built-in tabletop. Its seed sequence is the
oracle subtask sequence of the task: the prompts ``OracleSubtasks`` gave the VLA, replan step by replan
step, in the first successful closed-loop rollout from the problem's seed-sequence seeds. The SFT LFP is
trained on oracle narration (the narrator reads the same simulator subtask), so this is the sequence a
perfectly trained π^SFT would narrate; the search phase gets its seed from one π^SFT rollout instead.
The candidates are the seed plus N trajectory-level rewrites from ``GrammarPerturber``, exactly as
``phases/search.py`` builds them.

Outcome pools. Every candidate gets ``pool_rollouts`` episodes with ``OpenLoopSequence`` and
``truth_rollouts`` more on disjoint seeds; the base arm (the task instruction, for Δ) gets the same on
seeds of its own. As in the search phase, rollout i of every candidate starts from the same seed (common
initial states across candidates) and the base arm's seeds are ``BASE_OFFSET`` above. All seeds lie in
a block at ``E8_SEED_SPACE`` (3·10⁹), far above every pipeline stage's block (``phases/rundir.py``
``stage_seed``: about 10⁶·(2 + run seed)) and the VLA's training seeds. The truth pool estimates each
arm's true success rate (mean ± s.e.); the true best is its argmax, and whether it is separated from the
runner-up by more than 2 paired standard errors is reported. Pools are cached in one .npz, written
after each (problem, arm, pool|truth) group finishes.

Repeated searches. Each of ``reps`` repetitions draws, per arm, a random order of that arm's pool (no
rollout twice within a search) and runs every method on it: rollout i of an arm in that repetition is
``pool[arm][order[i]]``, for every method alike (common random numbers). With ``paired_arms`` (the
default) all candidates share one order, so rollout i of every candidate starts from the same initial
state, as in the search phase; the base arm has its own order. Methods: successive halving with the
demo's and the paper's allocation (G scaled to the number of candidates), SH at half the paper's
budget, and LUCB / successive elimination at several δ. Reported per problem and pooled: candidate
rollouts spent, rounds, P(true best), P(within ε = 0.05 of the best), regret against the truth, and the
winner's-curse bias of the chosen arm's Δ̂ against its true Δ, all ± s.e. over repetitions (an arm
tied with the truth's best counts as the best). These s.e. are the search-to-search spread given the
pools: they include neither the truth pool's own uncertainty nor the luck of the one pool draw per arm,
which a method that reads most of a pool (successive halving's kept arms read 100 of it) inherits
almost entirely. Use pools several times larger than any method's per-arm spend to shrink that.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.phases.best_arm import BASE
from vlasteer.phases.best_arm import BestArmConfig
from vlasteer.phases.best_arm import make_search

E8_SEED_SPACE = 3_000_000_000
"""First episode seed of this bench: far above every pipeline stage's seeds and the VLA's training seeds."""
PROBLEM_STRIDE = 1_000_000
"""Seed block of problem p: E8_SEED_SPACE + p · PROBLEM_STRIDE."""
TRUTH_OFFSET = 500_000
"""Truth-pool seeds sit this far above the search pool's, so the two never share an initial state."""
BASE_OFFSET = 50_000
"""Base-arm seeds sit this far above the candidates' (as ``phases/rundir.BASE_OFFSET``): independent draws."""
SEEDSEQ_OFFSET = 900_000
"""Seeds of the closed-loop oracle rollouts that give the seed sequence."""
KINDS = ("pool", "truth")
FORMAT = "vlasteer.bench.e8_tabletop/1"
SH_PAPER = "successive_halving (paper: 25, top G +75)"


@dataclass(frozen=True)
class Args:
    """E8 on the tabletop: successive halving against adaptive best-arm search, on cached rollout pools."""

    tasks: tuple[str, ...] = ("cube_sort", "mug_plate", "bowl_drawer")
    """Tasks to search (one problem each); pick ones where oracle subtasks beat the task instruction."""
    context: str = "viewpoint/nominal"
    """CONDITION/PERTURBATION of every problem (viewpoint = the LFP's training scene)."""
    candidates: int = 8
    """Grammar rewrites of the seed sequence per problem (the paper's N is 16); the seed is one more arm."""
    pool_rollouts: int = 150
    """Search-pool episodes per arm; must cover the most rollouts any method gives one arm."""
    truth_rollouts: int = 150
    """Truth-pool episodes per arm, on seeds disjoint from the search pool."""
    reps: int = 300
    """Seeded repeated searches per method and problem."""
    deltas: tuple[float, ...] = (0.05, 0.1, 0.2)
    """Confidence levels δ of the adaptive methods."""
    epsilon_good: float = 0.05
    """A choice within this success rate of the true best counts as epsilon-good."""
    paired_arms: bool = True
    """All candidates share one pool order per repetition (common initial states, as in the search phase)."""
    batch_size: int = 128
    """Environment slots for building the pools."""
    seed: int = 0
    """Seeds the grammar rewrites, the VLA's noise and the repeated searches."""
    seed_sequence_tries: int = 32
    """Closed-loop oracle rollouts tried for the seed sequence (the first success is used)."""
    pools: str = "runs/e8_tabletop/pools.npz"
    """Cache of the outcome pools; built (and resumed) here unless --analysis-only."""
    analysis_only: bool = False
    """Only analyse cached pools; fail if any pool is missing instead of rolling it out."""
    fresh_draw: int = 0
    """If > 0, also replay every method on simulated pools of this many fresh Bernoulli draws per arm at
    each arm's measured rate (search and truth pools together): no pool reuse, independent arms."""
    vla_checkpoint: str | None = None
    """Built-in VLA checkpoint (None = the shipped one)."""
    json: str | None = None
    """Write the problems, the table and the verdicts here as JSON."""
    plot: str | None = None
    """Write the spent-vs-quality plot here (PNG)."""

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks must name at least one task, e.g. --tasks cube_sort mug_plate")
        if self.context.count("/") != 1:
            raise ValueError(
                f"context must be CONDITION/PERTURBATION, e.g. viewpoint/nominal; got {self.context!r}"
            )
        if self.candidates < 1:
            raise ValueError(f"candidates must be at least 1, got {self.candidates}")
        for name in ("pool_rollouts", "truth_rollouts"):
            if not 2 <= getattr(self, name) < BASE_OFFSET:
                raise ValueError(f"{name} must be in [2, {BASE_OFFSET}), got {getattr(self, name)}")
        if self.reps < 2:
            raise ValueError(f"reps must be at least 2 (standard errors), got {self.reps}")
        if not self.deltas or not all(0 < d < 1 for d in self.deltas):
            raise ValueError(f"deltas must be in (0, 1), got {self.deltas}")
        if len(self.tasks) > 1000:
            raise ValueError(f"at most 1000 problems fit the seed space, got {len(self.tasks)} tasks")


# --------------------------------------------------------------------------------------------
# Problems and their seeds
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Problem:
    """One (task, context) search: its candidate sequences and its block of episode seeds."""

    task: str
    condition: str
    perturbation: str
    index: int
    """Seed block: problem i uses seeds E8_SEED_SPACE + i · PROBLEM_STRIDE + ..."""
    arms: tuple[tuple[str, tuple[str, ...]], ...]
    """(candidate id, language sequence by replan step); the seed sequence first."""

    @property
    def id(self) -> str:
        return f"{self.task}@{self.condition}/{self.perturbation}"

    @property
    def names(self) -> list[str]:
        return [a for a, _ in self.arms]

    def seeds(self, arm: str, kind: str, n: int) -> np.ndarray:
        """(n,) episode seeds of ``arm``'s ``kind`` pool (kind: pool or truth)."""
        first = E8_SEED_SPACE + self.index * PROBLEM_STRIDE
        first += TRUTH_OFFSET if kind == "truth" else 0
        first += BASE_OFFSET if arm == BASE else 0
        return first + np.arange(n, dtype=np.int64)

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "condition": self.condition,
            "perturbation": self.perturbation,
            "index": self.index,
            "arms": {a: list(s) for a, s in self.arms},
        }


def _key(problem: Problem, arm: str, kind: str) -> str:
    return f"{problem.id}:{'base' if arm == BASE else arm}:{kind}"


class PoolCache:
    """Outcome pools in one .npz: ``<problem>:<arm>:<pool|truth>`` -> (K,) bool, plus a JSON ``meta``
    entry with each problem's candidates. Written atomically after every finished group."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.arrays: dict[str, np.ndarray] = {}
        self.meta: dict[str, Any] = {"format": FORMAT, "problems": {}}
        if self.path.is_file():
            try:
                with np.load(self.path) as data:
                    self.meta = json.loads(str(data["meta"]))
                    self.arrays = {k: data[k] for k in data.files if k != "meta"}
            except (OSError, ValueError, KeyError) as err:
                raise VlasteerError(
                    f"{self.path} is not a readable E8 pool cache ({err}); delete it to rebuild the pools."
                ) from None
            if self.meta.get("format") != FORMAT:
                raise VlasteerError(
                    f"{self.path} has format {self.meta.get('format')!r}, expected {FORMAT!r}; "
                    "delete it or pass another --pools."
                )

    def problem(self, problem_id: str) -> dict[str, Any] | None:
        return self.meta["problems"].get(problem_id)

    def register(self, problem: Problem) -> None:
        """Record ``problem``'s candidates; refuse if the cache holds other candidates under its id."""
        old = self.problem(problem.id)
        new = problem.to_dict()
        if old is not None and old != new:
            raise VlasteerError(
                f"{self.path} holds pools of {problem.id} for other candidates or seeds than this run's "
                "(another --seed, --candidates or VLA?). Delete it or pass another --pools."
            )
        if old is None:
            self.meta["problems"][problem.id] = new
            self._write()

    def has(self, key: str, n: int) -> bool:
        return key in self.arrays and self.arrays[key].size >= n

    def get(self, key: str, n: int) -> np.ndarray:
        if not self.has(key, n):
            raise VlasteerError(
                f"{self.path} has no pool {key!r} of {n} episodes; run without --analysis-only to build it."
            )
        return self.arrays[key][:n]

    def put(self, key: str, outcomes: np.ndarray) -> None:
        self.arrays[key] = np.asarray(outcomes, dtype=bool)
        self._write()

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp.npz")
        np.savez_compressed(tmp, meta=np.array(json.dumps(self.meta)), **self.arrays)
        os.replace(tmp, self.path)


def oracle_seed_sequence(
    env, vla, task: str, condition: str, perturbation: str, seeds: Sequence[int], rng_seed: int
) -> tuple[list[str], int]:
    """The prompts OracleSubtasks gave the VLA in the first successful closed-loop rollout among
    ``seeds``, and that rollout's seed."""
    from vlasteer.rollouts.language_sources import OracleSubtasks
    from vlasteer.rollouts.rollout import run_episodes

    specs = [EpisodeSpec(task, condition, int(s), perturbation) for s in seeds]
    results = run_episodes(env, vla, OracleSubtasks(), specs, rng_seed=rng_seed, progress=False)
    for r in results:
        if r.ok and r.success and r.prompts:
            return list(r.prompts), int(r.spec.seed)
    raise VlasteerError(
        f"no closed-loop oracle rollout of {task} @ {condition}/{perturbation} succeeded in {len(specs)} "
        "tries, so there is no seed sequence; raise --seed-sequence-tries or pick a task the VLA can do."
    )


def make_problems(args: Args, cache: PoolCache, backends: Callable[[], tuple[Any, Any]]) -> list[Problem]:
    """Seed sequence and grammar rewrites per task (read from the cache when it has them);
    ``backends()`` returns (env, vla), called only when a seed sequence must be rolled out."""
    from vlasteer.envs.tabletop import get_task
    from vlasteer.perturbers.grammar import GrammarPerturber

    condition, perturbation = args.context.split("/")
    problems = []
    for index, task in enumerate(args.tasks):
        pid = f"{task}@{args.context}"
        known = cache.problem(pid)
        if known is not None and len(known["arms"]) == args.candidates + 1 and known["index"] == index:
            arms = tuple((a, tuple(s)) for a, s in known["arms"].items())
        else:
            if args.analysis_only:
                raise VlasteerError(
                    f"{cache.path} has no candidates of {pid} with {args.candidates} rewrites; "
                    "run without --analysis-only to build them."
                )
            first = E8_SEED_SPACE + index * PROBLEM_STRIDE + SEEDSEQ_OFFSET
            seq, _ = oracle_seed_sequence(
                *backends(),
                task,
                condition,
                perturbation,
                range(first, first + args.seed_sequence_tries),
                args.seed,
            )
            instruction = get_task(task).instruction_for(perturbation)
            rewrites = GrammarPerturber().perturb(
                seq, instruction, args.candidates, mode="trajectory", seed=args.seed
            )
            if len(rewrites) < args.candidates:
                raise VlasteerError(
                    f"the grammar found only {len(rewrites)} rewrites of the {task} seed sequence; lower --candidates."
                )
            arms = (("seed", tuple(seq)), *((f"cand{i:02d}", tuple(r)) for i, r in enumerate(rewrites)))
        problem = Problem(task, condition, perturbation, index, arms)
        cache.register(problem)
        problems.append(problem)
    return problems


def build_pools(
    problems: Sequence[Problem],
    cache: PoolCache,
    env,
    vla,
    *,
    sizes: Mapping[str, int],
    rng_seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll out every (problem, arm, kind) group the cache lacks, in one batched run; each group is
    cached as soon as its last episode finishes, so a killed build resumes with the groups left.
    ``sizes``: episodes per arm for each kind ("pool", "truth"). Returns what was run and how fast."""
    from vlasteer.rollouts.language_sources import OpenLoopSequence
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import run_episodes

    specs, sources, groups = [], [], []  # groups[g] = (key, n); per spec: its group and position
    owner: list[tuple[int, int]] = []
    for problem in problems:
        arm_source = {BASE: TaskInstruction(), **{a: OpenLoopSequence(s) for a, s in problem.arms}}
        for kind, n in sizes.items():
            for arm in (*problem.names, BASE):
                key = _key(problem, arm, kind)
                if cache.has(key, n):
                    continue
                g = len(groups)
                groups.append((key, n))
                for pos, seed in enumerate(problem.seeds(arm, kind, n)):
                    specs.append(
                        EpisodeSpec(problem.task, problem.condition, int(seed), problem.perturbation)
                    )
                    sources.append(arm_source[arm])
                    owner.append((g, pos))
    if not specs:
        return {"groups": 0, "episodes": 0, "seconds": 0.0, "episodes_per_s": None}
    outcomes = [np.zeros(n, dtype=bool) for _, n in groups]
    done = [0] * len(groups)
    failed: list[int] = [0] * len(groups)
    errors: list[str] = []

    def on_result(r) -> None:
        g, pos = owner[r.index]
        done[g] += 1
        if r.ok:
            outcomes[g][pos] = bool(r.success)
        else:
            failed[g] += 1
            errors.append(f"{groups[g][0]}[{pos}]: {r.error}")
        if done[g] == groups[g][1] and not failed[g]:
            cache.put(groups[g][0], outcomes[g])

    t0 = time.perf_counter()
    run_episodes(env, vla, sources, specs, rng_seed=rng_seed, progress=progress, on_result=on_result)
    seconds = time.perf_counter() - t0
    # kept with the pools, so an --analysis-only rerun still reports what building them cost
    cache.meta.setdefault("builds", []).append({"episodes": len(specs), "seconds": seconds})
    cache._write()
    if errors:
        raise VlasteerError(
            f"{len(errors)} episodes ended in infrastructure faults (first: {errors[0]}); their groups were not "
            "cached. Rerun to retry them: finished groups are kept."
        )
    return {
        "groups": len(groups),
        "episodes": len(specs),
        "seconds": seconds,
        "episodes_per_s": len(specs) / seconds,
    }


# --------------------------------------------------------------------------------------------
# Repeated searches on the pools
# --------------------------------------------------------------------------------------------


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


def plot(rows: Sequence[Mapping[str, Any]], path: str | Path, *, main_measure: str, title: str) -> Path:
    """Rollouts spent against P(within ε) (or P(best)) per method, pooled over problems."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"successive_halving": "tab:blue", "lucb": "tab:orange", "elimination": "tab:green"}
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for r in (r for r in rows if r["problem"] == "all"):
        ax.errorbar(
            r["spent"],
            r[main_measure],
            xerr=r["spent_se"],
            yerr=r[f"{main_measure}_se"],
            fmt="o",
            color=colours[r["family"]],
            capsize=3,
        )
        ax.annotate(
            r["method"],
            (r["spent"], r[main_measure]),
            fontsize=6.5,
            xytext=(4, 3),
            textcoords="offset points",
        )
    for family, colour in colours.items():
        ax.plot([], [], "o", color=colour, label=family)
    ax.set_xlabel("candidate rollouts spent per search (mean over problems)")
    ax.set_ylabel(
        "P(chosen within 0.05 of the true best)" if main_measure == "good" else "P(true best chosen)"
    )
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


@dataclass
class _Backends:
    """The tabletop and the built-in VLA, built on first use (analysis-only runs never load them)."""

    args: Args
    made: dict[str, Any] = field(default_factory=dict)

    def get(self) -> tuple[Any, Any]:
        if not self.made:
            from vlasteer.envs.tabletop import TabletopConfig
            from vlasteer.envs.tabletop import TabletopEnv
            from vlasteer.vlas.builtin import load_builtin_vla

            self.made["env"] = TabletopEnv(self.args.batch_size, TabletopConfig())
            self.made["vla"] = load_builtin_vla(self.args.vla_checkpoint)
        return self.made["env"], self.made["vla"]


def analyse(
    args: Args, problems: Sequence[Problem], cache: PoolCache, progress: Callable[[str], None] = print
) -> dict[str, Any]:
    """Truth per problem, the repeated searches, the table and the verdicts (everything the JSON holds)."""
    n_arms = args.candidates + 1
    configs = methods(n_arms, args.deltas)
    per_problem, truths, problem_rows = {}, {}, []
    for p in problems:
        names = p.names
        pool = np.stack([cache.get(_key(p, a, "pool"), args.pool_rollouts) for a in names])
        truth = truth_of(
            np.stack([cache.get(_key(p, a, "truth"), args.truth_rollouts) for a in names]),
            cache.get(_key(p, BASE, "truth"), args.truth_rollouts),
        )
        base_pool = cache.get(_key(p, BASE, "pool"), args.pool_rollouts)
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


def fresh_draw_check(args: Args, problems: Sequence[Problem], cache: PoolCache) -> dict[str, Any]:
    """The same comparison on simulated fresh rollouts: arm a's outcomes are Bernoulli(r_a), r_a its
    measured rate over the search and truth pools, and the truth is r itself. It removes the reuse of
    one finite pool across repetitions, at the price of independent arms (no shared initial states)."""
    configs = methods(args.candidates + 1, args.deltas)
    per_problem = {}
    for p in problems:
        both = [
            np.concatenate(
                [
                    cache.get(_key(p, a, "pool"), args.pool_rollouts),
                    cache.get(_key(p, a, "truth"), args.truth_rollouts),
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


def _print(result: Mapping[str, Any], args: Args) -> None:
    for p in result["problems"]:
        truth = "  ".join(f"{a}={v['mean']:.2f}" for a, v in p["truth"].items())
        print(
            f"{p['problem']}: base {p['truth_base']['mean']:.2f}±{p['truth_base']['se']:.2f}; truth {truth}; best "
            f"{p['true_best']} by {p['gap']:+.3f}±{p['gap_se']:.3f} over {p['runner_up']} "
            f"({'separated' if p['separated'] else 'NOT separated'} at 2 s.e.)"
        )
    header = (
        f"{'problem':28s} {'method':44s} {'rollouts':>9s} {'rounds':>6s} {'P(best)':>13s} {'P(eps-good)':>13s} "
        f"{'regret':>15s} {'Δ̂ bias':>15s}"
    )
    print("\n" + header + "\n" + "-" * len(header))
    for r in result["rows"]:
        print(
            f"{r['problem']:28s} {r['method']:44s} {r['spent']:9.0f} {r['rounds']:6.1f} "
            f"{r['hit']:6.3f}±{r['hit_se']:.3f} {r['good']:6.3f}±{r['good_se']:.3f} "
            f"{r['regret']:7.4f}±{r['regret_se']:.4f} {r['bias']:+7.4f}±{r['bias_se']:.4f}"
        )
    mm = result["main_measure"]
    print(
        f"\nmain quality measure: {'P(true best)' if mm == 'hit' else f'P(within {args.epsilon_good} of the best)'}"
    )
    for m, v in result["verdicts"].items():
        q = v[f"{mm}_diff"]
        print(
            f"{m:44s} rollouts {v['rollout_ratio']:.2f}x SH; {mm} diff {q[0]:+.3f}±{q[1]:.3f}; regret diff "
            f"{v['regret_diff'][0]:+.4f}±{v['regret_diff'][1]:.4f}; target {'MET' if v['met'] else 'NOT met'}"
        )


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(Args, argv, prog="bench/search_efficiency_tabletop.py", description=__doc__.split("\n\n")[0])
    cache = PoolCache(args.pools)
    backends = _Backends(args)
    t0 = time.perf_counter()
    problems = make_problems(args, cache, backends.get)
    sizes = {"pool": args.pool_rollouts, "truth": args.truth_rollouts}
    missing = [
        _key(p, a, k)
        for p in problems
        for a in (*p.names, BASE)
        for k, n in sizes.items()
        if not cache.has(_key(p, a, k), n)
    ]
    build = {"groups": 0, "episodes": 0, "seconds": 0.0, "episodes_per_s": None}
    if missing and not args.analysis_only:
        build = build_pools(problems, cache, *backends.get(), sizes=sizes, rng_seed=args.seed)
        if build["episodes"]:
            print(
                f"built {build['groups']} pools: {build['episodes']} episodes in {build['seconds']:.0f} s "
                f"({build['episodes_per_s']:.2f} episodes/s)",
                file=sys.stderr,
            )
    builds = cache.meta.get("builds", [])
    if builds:
        episodes, seconds = sum(b["episodes"] for b in builds), sum(b["seconds"] for b in builds)
        build["all_builds"] = {"episodes": episodes, "seconds": seconds, "episodes_per_s": episodes / seconds}
    result = analyse(args, problems, cache, progress=lambda s: print(s, file=sys.stderr))
    _print(result, args)
    if args.fresh_draw:
        result["fresh_draw"] = fresh_draw_check(args, problems, cache)
        print(f"\nfresh-draw check ({args.fresh_draw} simulated draws per arm at the measured rates):")
        for r in (r for r in result["fresh_draw"]["rows"] if r["problem"] == "all"):
            print(
                f"{r['method']:44s} {r['spent']:6.0f} rollouts  P(eps-good) {r['good']:.3f}±{r['good_se']:.3f}  "
                f"regret {r['regret']:.4f}±{r['regret_se']:.4f}"
            )
        for m, v in result["fresh_draw"]["verdicts"].items():
            print(
                f"{m:44s} good diff {v['good_diff'][0]:+.3f}±{v['good_diff'][1]:.3f}; target {'MET' if v['met'] else 'NOT met'}"
            )
    elapsed = time.perf_counter() - t0
    if args.plot:
        plot(
            result["rows"],
            args.plot,
            main_measure=result["main_measure"],
            title=f"E8 on the tabletop ({args.context}): {len(problems)} problems x {args.candidates + 1} candidates, "
            f"{args.reps} searches each",
        )
    if args.json:
        write_json(
            args.json,
            {
                "experiment": "E8",
                "setting": "tabletop",
                "args": args,
                **result,
                "pool_build": build,
                "elapsed_s": elapsed,
                "note": (
                    "real tabletop rollouts with the built-in VLA; searches replayed on cached outcome pools with common "
                    "random numbers across methods; truth from a disjoint truth pool per arm; s.e. over repetitions "
                    "exclude the truth pool's own uncertainty"
                ),
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
