"""E8 on the tabletop, the rollouts: search problems, their seed blocks and the cached outcome pools.

Each problem is one (task, context): the oracle seed sequence and N grammar rewrites as candidates.
Every arm gets a search pool and a disjoint truth pool of open-loop episodes, cached in one .npz
(``PoolCache``) and resumed by ``build_pools``. ``bench/search_efficiency_tabletop.py`` documents the
design; ``search_replay.py`` replays the searches on these pools.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.phases.best_arm_config import BASE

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


@dataclass(frozen=True)
class TabletopSearchArgs:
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


def pool_key(problem: Problem, arm: str, kind: str) -> str:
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


def make_problems(
    args: TabletopSearchArgs, cache: PoolCache, backends: Callable[[], tuple[Any, Any]]
) -> list[Problem]:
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
                key = pool_key(problem, arm, kind)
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


@dataclass
class Backends:
    """The tabletop and the built-in VLA, built on first use (analysis-only runs never load them)."""

    args: TabletopSearchArgs
    made: dict[str, Any] = field(default_factory=dict)

    def get(self) -> tuple[Any, Any]:
        if not self.made:
            from vlasteer.envs.tabletop import TabletopConfig
            from vlasteer.envs.tabletop import TabletopEnv
            from vlasteer.vlas.builtin import load_builtin_vla

            self.made["env"] = TabletopEnv(self.args.batch_size, TabletopConfig())
            self.made["vla"] = load_builtin_vla(self.args.vla_checkpoint)
        return self.made["env"], self.made["vla"]
