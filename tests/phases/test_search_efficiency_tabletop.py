"""E8 on the tabletop (``phases/search_pools.py``, ``phases/search_replay.py``): repeated-search analysis, pool builder."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.errors import VlasteerError
from vlasteer.phases.best_arm_config import BASE
from vlasteer.phases.best_arm_config import BestArmConfig
from vlasteer.phases.search_pools import E8_SEED_SPACE
from vlasteer.phases.search_pools import KINDS
from vlasteer.phases.search_pools import PROBLEM_STRIDE
from vlasteer.phases.search_pools import PoolCache
from vlasteer.phases.search_pools import Problem
from vlasteer.phases.search_pools import TabletopSearchArgs
from vlasteer.phases.search_pools import build_pools
from vlasteer.phases.search_pools import pool_key
from vlasteer.phases.search_replay import METRICS
from vlasteer.phases.search_replay import e8_tabletop
from vlasteer.phases.search_replay import e8_tabletop_record
from vlasteer.phases.search_replay import methods
from vlasteer.phases.search_replay import paper_sh_name
from vlasteer.phases.search_replay import repeated_searches
from vlasteer.phases.search_replay import truth_of
from vlasteer.phases.search_replay_plot import plot
from vlasteer.testing.fakes import PointReachEnv
from vlasteer.testing.fakes import PromptedPointVLA

MEANS = np.array([0.30, 0.35, 0.40, 0.30, 0.80, 0.35, 0.45, 0.25, 0.40])
"""Nine candidates with one clearly best (index 4)."""


def _pools(rng, means, k):
    return rng.random((means.size, k)) < means[:, None]


def _synthetic(k_pool=150, k_truth=2000):
    rng = np.random.default_rng(7)
    names = [f"c{i}" for i in range(MEANS.size)]
    pool = _pools(rng, MEANS, k_pool)
    base_pool = rng.random(k_pool) < 0.3
    truth = truth_of(_pools(rng, MEANS, k_truth), rng.random(k_truth) < 0.3)
    return names, pool, base_pool, truth


def test_repeated_searches_select_the_known_best_with_consistent_spending():
    names, pool, base_pool, truth = _synthetic()
    assert truth.best == 4
    assert truth.separated
    configs = methods(len(names), (0.1,))
    sh, lucb, elim = (
        paper_sh_name(configs),
        "lucb (half budget, delta=0.1)",
        "elimination (half budget, delta=0.1)",
    )
    chosen = {m: configs[m] for m in (sh, lucb, elim)}
    out = repeated_searches(chosen, names, pool, base_pool, truth, reps=40, seed=0)
    for m, v in out.items():
        assert v["hit"].mean() >= 0.9, m
        assert np.all(v["good"] >= v["hit"]), m  # the true best is always within epsilon of itself
        assert np.allclose(v["regret"][v["hit"] == 1], 0.0), m
    # successive halving spends its schedule exactly, in two rounds; adaptive methods stay within half of it
    assert np.all(out[sh]["spent"] == configs[sh].sh_budget(len(names)))
    assert np.all(out[sh]["rounds"] == 2)
    for m in (lucb, elim):
        assert np.all(out[m]["spent"] <= configs[sh].sh_budget(len(names)) // 2)
        assert np.all(out[m]["spent"] >= len(names) * configs[m].warmup_rollouts)
    # a clear best is found well before the budget runs out
    assert out[lucb]["spent"].mean() < configs[sh].sh_budget(len(names)) // 2


def test_common_random_numbers_make_repetitions_reproducible():
    names, pool, base_pool, truth = _synthetic()
    configs = {"sh": BestArmConfig(keep_top=4), "lucb": BestArmConfig(keep_top=4, method="lucb")}
    a = repeated_searches(configs, names, pool, base_pool, truth, reps=5, seed=3)
    b = repeated_searches(configs, names, pool, base_pool, truth, reps=5, seed=3)
    for m in configs:
        for key in METRICS:
            np.testing.assert_array_equal(a[m][key], b[m][key])


def test_a_search_that_outruns_its_pool_is_refused():
    names, pool, base_pool, truth = _synthetic(k_pool=60)
    with pytest.raises(VlasteerError, match="raise --pool-rollouts"):
        repeated_searches({"sh": BestArmConfig(keep_top=4)}, names, pool, base_pool, truth, reps=2, seed=0)


def test_an_arm_tied_with_the_true_best_counts_as_the_best():
    rng = np.random.default_rng(2)
    outcomes = rng.random(200) < 0.5
    truth = truth_of(np.stack([outcomes, outcomes, ~outcomes]), rng.random(200) < 0.3)
    pool = np.stack([rng.random(150) < 0.5, rng.random(150) < 0.5, rng.random(150) < 0.5])
    names = ["a", "b", "c"]
    out = repeated_searches(
        {"sh": BestArmConfig(keep_top=2)}, names, pool, rng.random(150) < 0.3, truth, reps=20, seed=0
    )
    chose_tied = out["sh"]["regret"] == 0.0
    np.testing.assert_array_equal(out["sh"]["hit"], chose_tied.astype(float))


def test_truth_separation_uses_the_paired_gap():
    rng = np.random.default_rng(0)
    shared = rng.random(400) < 0.5
    # two arms that differ on only 30 of 400 shared initial states: a small gap, but paired it is clear
    close = np.stack([shared, shared.copy()])
    close[0, np.flatnonzero(~shared)[:30]] = True
    t = truth_of(close, rng.random(400) < 0.3)
    assert t.best == 0
    assert t.gap == pytest.approx(30 / 400)
    assert t.separated
    same = truth_of(np.stack([shared, np.roll(shared, 1)]), rng.random(400) < 0.3)
    assert not same.separated


def _point_problem(index=0):
    arms = (("seed", ("move up", "move to the left")), ("cand00", ("go up", "go left")), ("cand01", ("up",)))
    return Problem("up_then_left", "nominal", "nominal", index, arms)


def test_pool_builder_resumes_skipping_finished_candidates(tmp_path):
    problem = _point_problem()
    sizes = {"pool": 6, "truth": 4}
    cache = PoolCache(tmp_path / "pools.npz")
    cache.register(problem)
    # a build killed after some groups: only seed/pool and base/truth were cached
    full = PoolCache(tmp_path / "full.npz")
    full.register(problem)
    first = build_pools([problem], full, PointReachEnv(4), PromptedPointVLA(), sizes=sizes, progress=False)
    assert first["groups"] == 8
    assert first["episodes"] == 4 * (6 + 4)
    for key in ("up_then_left@nominal/nominal:seed:pool", "up_then_left@nominal/nominal:base:truth"):
        cache.put(key, full.arrays[key])

    reopened = PoolCache(tmp_path / "pools.npz")
    resumed = build_pools(
        [problem], reopened, PointReachEnv(4), PromptedPointVLA(), sizes=sizes, progress=False
    )
    assert resumed["groups"] == 6
    assert resumed["episodes"] == 3 * 6 + 3 * 4
    # the same seeds give the same outcomes, however the build was split
    final = PoolCache(tmp_path / "pools.npz")
    assert set(final.arrays) == set(full.arrays)
    for key, value in full.arrays.items():
        np.testing.assert_array_equal(final.arrays[key], value)
    assert [b["episodes"] for b in final.meta["builds"]] == [3 * 6 + 3 * 4]  # the build's cost is kept
    again = build_pools([problem], final, PointReachEnv(4), PromptedPointVLA(), sizes=sizes, progress=False)
    assert again["episodes"] == 0


def test_seeds_keep_pools_truth_and_base_apart():
    p = _point_problem(index=2)
    seeds = {(arm, kind): set(p.seeds(arm, kind, 100).tolist()) for arm in ("seed", BASE) for kind in KINDS}
    assert seeds[("seed", "pool")] == set(p.seeds("cand00", "pool", 100).tolist())  # common initial states
    blocks = list(seeds.values())
    assert all(a.isdisjoint(b) for i, a in enumerate(blocks) for b in blocks[i + 1 :])
    assert min(min(s) for s in blocks) >= E8_SEED_SPACE + 2 * PROBLEM_STRIDE


def test_cache_refuses_other_candidates_under_the_same_problem(tmp_path):
    cache = PoolCache(tmp_path / "pools.npz")
    cache.register(_point_problem())
    other = Problem("up_then_left", "nominal", "nominal", 0, (("seed", ("move up",)),))
    with pytest.raises(VlasteerError, match="other candidates"):
        PoolCache(tmp_path / "pools.npz").register(other)


def test_analysis_only_run_writes_the_json_the_report_reads(tmp_path):
    rng = np.random.default_rng(1)
    cache = PoolCache(tmp_path / "pools.npz")
    arms = (("seed", ("pick up the green cube",)), *((f"cand{i:02d}", (f"rewrite {i}",)) for i in range(8)))
    problem = Problem("cube_sort", "viewpoint", "nominal", 0, arms)
    cache.register(problem)
    for kind, k in (("pool", 120), ("truth", 300)):
        for i, (arm, _) in enumerate(arms):
            cache.put(pool_key(problem, arm, kind), rng.random(k) < MEANS[i])
        cache.put(pool_key(problem, BASE, kind), rng.random(k) < 0.3)
    out, png = tmp_path / "e8.json", tmp_path / "e8.png"
    argv = ["--tasks", "cube_sort", "--pools", str(tmp_path / "pools.npz"), "--analysis-only", "--reps", "4"]
    argv += ["--fresh-draw", "200", "--pool-rollouts", "120", "--truth-rollouts", "300"]
    argv += ["--json", str(out), "--plot", str(png)]
    args = parse(TabletopSearchArgs, argv, prog="bench/search_efficiency_tabletop.py", description="")
    result = e8_tabletop(args, progress=lambda _: None)
    write_json(args.json, e8_tabletop_record(args, result))
    plot(result["rows"], args.plot, main_measure=result["main_measure"], title="E8")
    data = json.loads(out.read_text())
    assert data["experiment"] == "E8"
    assert data["setting"] == "tabletop"
    assert data["problems"][0]["true_best"] == "cand03"  # MEANS[4] is arm 4 = cand03
    method_names = {r["method"] for r in data["rows"] if r["problem"] == "all"}
    assert len(method_names) == len(methods(9, TabletopSearchArgs().deltas))
    row = data["rows"][0]
    for key in METRICS:
        assert isinstance(row[key], float)
        assert isinstance(row[f"{key}_se"], float)
    assert all("met" in v and "rollout_ratio" in v for v in data["verdicts"].values())
    assert png.stat().st_size > 0
    fresh = data["fresh_draw"]
    assert fresh["pool_size"] == 200
    assert {r["method"] for r in fresh["rows"] if r["problem"] == "all"} == method_names
    # a pool the cache lacks is a clear error in analysis-only mode, not a silent rollout
    with pytest.raises(VlasteerError, match="without --analysis-only"):
        e8_tabletop(dataclasses.replace(args, truth_rollouts=400), progress=lambda _: None)
