"""Calibrate's statistics from known Δ̂ and ψ: Δ̂ per combination, D_cal rows, and q̂ (pooled and per task)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.calibrate import d_cal_rows
from vlasteer.phases.calibrate import fit_threshold
from vlasteer.phases.calibrate import prompt_groups
from vlasteer.phases.improvement import delta_hat
from vlasteer.phases.schema import CalibrateConfig
from vlasteer.thresholds import MondrianThreshold


def _rollouts(outcomes):
    """None marks a rollout that failed to run (an infrastructure fault)."""
    return [
        SimpleNamespace(ok=o is not None, success=bool(o), spec=EpisodeSpec("t", "c", i, "p"))
        for i, o in enumerate(outcomes)
    ]


def test_delta_hat_is_steered_minus_base_success_over_the_rollouts_that_ran():
    est = delta_hat(_rollouts([1, 1, 0, None]), _rollouts([1, 0, 0, 0, None]))
    assert est["steered_success"] == pytest.approx(2 / 3)
    assert est["base_success"] == pytest.approx(1 / 4)
    assert est["delta_hat"] == pytest.approx(2 / 3 - 1 / 4)
    assert (est["n"], est["n_base"]) == (3, 4)
    assert math.isnan(delta_hat(_rollouts([None, None]), _rollouts([1]))["delta_hat"])


def combo(cond, pert, task, delta, seeds):
    return {"condition": cond, "perturbation": pert, "task": task, "delta_hat": delta, "seeds": seeds}


def test_d_cal_has_one_row_per_steered_seed_labelled_with_its_combination_delta():
    per_combo = [
        combo("lighting", "sood1", "cube_sort", 0.25, [10, 11]),
        combo("lighting", "sood2", "cube_sort", float("nan"), []),  # an arm with no rollout: no rows
        combo("distractors", "sood1", "stack", -0.5, [10, 12]),
    ]
    rows = d_cal_rows(per_combo)
    assert [(r["task"], r["condition"], r["perturbation"], r["seed"], r["delta_hat"]) for r in rows] == [
        ("cube_sort", "lighting", "sood1", 10, 0.25),
        ("cube_sort", "lighting", "sood1", 11, 0.25),
        ("stack", "distractors", "sood1", 10, -0.5),
        ("stack", "distractors", "sood1", 12, -0.5),
    ]


def _rows(deltas, tasks):
    return [{"delta_hat": d, "task": t} for d, t in zip(deltas, tasks, strict=True)]


def test_threshold_is_the_conformal_rank_of_the_harmful_scores():
    rng = np.random.default_rng(0)
    scores = rng.normal(size=40)
    deltas = np.where(np.arange(40) % 2 == 0, -0.25, 0.0)  # Δ̂ = 0 counts as helpful: 20 harmful rows
    threshold, messages = fit_threshold(CalibrateConfig(alpha=0.1), scores, _rows(deltas, ["a"] * 40))
    harmful = np.sort(scores[deltas < 0])
    k = math.ceil((20 + 1) * (1 - 0.1))  # 19
    assert messages == []
    assert (threshold.m, threshold.k) == (20, k)
    assert threshold.q_hat == pytest.approx(harmful[k - 1])
    # at α = 0.1 the rule needs ⌈1/α⌉ − 1 = 9 harmful rows; with 5, q̂ = +inf and the stage is told why
    few, messages = fit_threshold(CalibrateConfig(alpha=0.1), scores[:10], _rows(deltas[:10], ["a"] * 10))
    assert few.q_hat == math.inf
    assert len(messages) == 1
    assert "harmful" in messages[0]


def test_per_task_threshold_is_each_task_s_own_rank():
    rng = np.random.default_rng(1)
    scores = rng.normal(size=60)
    tasks = ["a"] * 30 + ["b"] * 30
    deltas = np.where(np.arange(60) % 3 == 0, 0.5, -0.5)  # 20 harmful rows per task
    threshold, _ = fit_threshold(CalibrateConfig(alpha=0.2, per_task=True), scores, _rows(deltas, tasks))
    assert isinstance(threshold, MondrianThreshold)
    k = math.ceil((20 + 1) * (1 - 0.2))  # 17
    for task, part in (("a", slice(0, 30)), ("b", slice(30, 60))):
        harmful = np.sort(scores[part][deltas[part] < 0])
        assert threshold.per_group[task].k == k
        assert threshold.per_group[task].q_hat == pytest.approx(harmful[k - 1])


def test_prompt_groups_maps_every_instruction_to_its_task_and_drops_shared_ones():
    texts = {
        ("cube_sort", "nominal"): "sort the cubes",
        ("cube_sort", "sood1"): "put the cubes away",
        ("stack", "nominal"): "stack the blocks",
        ("stack", "sood1"): "put the cubes away",  # shared by two tasks: neither task's q̂ applies
    }
    run = SimpleNamespace(
        benchmark=SimpleNamespace(perturbations=("nominal", "sood1")),
        instruction=lambda task, pert: texts[(task, pert)],
    )
    assert prompt_groups(run, ["cube_sort", "stack"]) == {
        "sort the cubes": "cube_sort",
        "stack the blocks": "stack",
    }
