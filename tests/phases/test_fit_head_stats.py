"""Fit-head's labels (π^RFT's Δ̂ per D_Δ row, its s.e.) and when it validates the head by context."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vlasteer.improvement_head_config import ImprovementHeadConfig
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


def test_head_label_contexts_add_each_tasks_label_there_on_top_of_d_deltas(tmp_path, monkeypatch):
    """``head_labels.contexts``: π^RFT's Δ̂ is measured in each extra context for every D_Δ task, once."""
    import vlasteer.phases.fit_head as fit_head
    from vlasteer.phases.rundir import RunDir
    from vlasteer.phases.schema import HeadLabelConfig
    from vlasteer.phases.schema import PipelineConfig

    asked = []

    def fake_paired_delta(run, stage, combos, n, prefix, steered_prefix=None):
        asked.extend(combos)
        return [
            combo(task, 0.1, 0.6, 0.5, n, n, [100 + i for i in range(n)])
            | {"condition": c, "perturbation": p}
            for c, p, task in combos
        ]

    monkeypatch.setattr(fit_head, "paired_delta", fake_paired_delta)
    monkeypatch.setattr("vlasteer.phases.rundir.lfp_digest", lambda path: "d1")
    (tmp_path / "checkpoints" / "rft").mkdir(parents=True)
    labels = HeadLabelConfig(source="rft", rollouts=2, contexts=("viewpoint/sood1", "viewpoint/nominal"))
    run = RunDir(PipelineConfig(run=tmp_path, head_labels=labels, progress=False))
    d_delta = [
        {
            "task": t,
            "condition": "viewpoint",
            "perturbation": "nominal",
            "context": "viewpoint/nominal",
            "seed": 1,
        }
        for t in ("cube_sort", "mug_plate")
    ]
    rows = fit_head.rft_delta_rows(run, d_delta)
    assert asked == [
        ("viewpoint", "nominal", "cube_sort"),
        ("viewpoint", "nominal", "mug_plate"),
        ("viewpoint", "sood1", "cube_sort"),
        ("viewpoint", "sood1", "mug_plate"),
    ]  # viewpoint/nominal is D_Δ's own context: measured once
    contexts = {(r["task"], r["context"]) for r in rows}
    assert contexts == {
        (t, c) for t in ("cube_sort", "mug_plate") for c in ("viewpoint/nominal", "viewpoint/sood1")
    }
    assert len(rows) == 4 * 2


def test_head_label_contexts_need_the_rft_labels_and_real_names():
    from vlasteer.errors import ConfigError
    from vlasteer.errors import UnknownNameError
    from vlasteer.phases.schema import HeadLabelConfig
    from vlasteer.phases.schema import PipelineConfig

    with pytest.raises(ConfigError, match=r"head_labels\.source rft"):
        HeadLabelConfig(source="search", contexts=("viewpoint/sood1",))
    with pytest.raises(ConfigError, match="viewpoint/sood1"):
        HeadLabelConfig(source="rft", contexts=("viewpoint/sood1/x",))
    with pytest.raises(UnknownNameError, match="nosuchscene"):
        PipelineConfig(head_labels=HeadLabelConfig(source="rft", contexts=("nosuchscene/sood1",)))
