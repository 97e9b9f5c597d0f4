"""Fit-head's labels (π^RFT's Δ̂ per D_Δ row, its s.e.) and when it validates the head by context."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlasteer.improvement_head import ImprovementHeadConfig
from vlasteer.phases.fit_head import context_validation
from vlasteer.phases.fit_head import rft_label_rows
from vlasteer.phases.fit_head import specs_of


def combo(task, delta, p_s, p_b, n, n_base, seeds):
    return {
        "condition": "nominal",
        "perturbation": "sood1",
        "task": task,
        "delta_hat": delta,
        "steered_success": p_s,
        "base_success": p_b,
        "n": n,
        "n_base": n_base,
        "seeds": seeds,
    }


def test_rft_labels_are_one_row_per_steered_seed_with_the_two_sample_se():
    per_combo = [
        combo("cube_sort", 0.75 - 0.4, 0.75, 0.4, 4, 5, [7, 8, 9, 10]),
        combo("stack", float("nan"), float("nan"), 0.5, 0, 4, []),  # no steered rollout ran: no rows
    ]
    context = {
        ("nominal", "sood1", "cube_sort"): "nominal/sood1",
        ("nominal", "sood1", "stack"): "nominal/sood1",
    }
    rows = rft_label_rows(per_combo, context)
    se = math.sqrt(0.75 * 0.25 / 4 + 0.4 * 0.6 / 5)
    assert [r["seed"] for r in rows] == [7, 8, 9, 10]
    for r in rows:
        assert (r["task"], r["condition"], r["perturbation"], r["context"]) == (
            "cube_sort",
            "nominal",
            "sood1",
            "nominal/sood1",
        )
        assert r["delta_hat"] == pytest.approx(0.35)
        assert r["delta_se"] == pytest.approx(se)
    assert [(s.task, s.condition, s.seed, s.perturbation) for s in specs_of(rows)] == [
        ("cube_sort", "nominal", seed, "sood1") for seed in (7, 8, 9, 10)
    ]


@pytest.mark.parametrize(
    "contexts",
    [
        [("cube_sort", "nominal/sood1")] * 4,
        [("cube_sort", "nominal/sood1")] * 2 + [("cube_sort", "lighting/sood1")] * 2,
    ],
)
def test_no_held_out_correlation_below_three_contexts(contexts):
    rows = [{"task": t, "context": c} for t, c in contexts]
    feats = np.zeros((len(rows), 3), np.float32)
    out = context_validation(feats, np.zeros(len(rows), np.float32), rows, ImprovementHeadConfig())
    n = len(set(contexts))
    assert out == {
        "n_contexts": n,
        "note": f"{n} (task, context) only: a held-out correlation needs at least 3",
    }


def test_contexts_are_told_apart_by_task_and_context_together():
    # the same context under three tasks is three held-out folds, so the head is validated
    rows = [{"task": t, "context": "nominal/sood1"} for t in ("a", "b", "c") for _ in range(4)]
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(12, 3)).astype(np.float32)
    delta = np.repeat([-0.5, 0.0, 0.5], 4).astype(np.float32)
    config = ImprovementHeadConfig(max_epochs=5)
    out = context_validation(feats, delta, rows, config)
    assert out["n_contexts"] == 3
    assert out["n_rows"] == 12
    assert "pearson" in out
    assert "context_pearson" in out
