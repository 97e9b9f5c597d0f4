"""The improvement head: fits a known function, reports honest validation numbers, round-trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.improvement_head import ImprovementHead
from vlasteer.improvement_head import MLPImprovementHead
from vlasteer.improvement_head import pearson
from vlasteer.improvement_head_config import ImprovementHeadConfig

torch.set_num_threads(1)


def _synthetic(n=400, d=16, seed=0):
    """Δ̂ as a smooth nonlinear function of badly scaled features (offsets ~1e3, scales 1e-2…1e2),
    so the head only fits it if it z-scores per dimension."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, d))
    scale = 10.0 ** rng.uniform(-2, 2, size=d)
    offset = rng.normal(size=d) * 1e3
    x = (z * scale + offset).astype(np.float32)
    w = rng.normal(size=d) / np.sqrt(d)
    y = 0.5 * np.tanh(z @ w) + 0.2 * np.sin(z[:, 0]) + rng.normal(0, 0.02, size=n)
    return x, y.astype(np.float32)


@pytest.fixture(scope="module")
def fitted():
    x, y = _synthetic()
    head = MLPImprovementHead()
    return head, head.fit(x, y), x, y


def test_fits_a_known_function(fitted):
    head, result, x, y = fitted
    assert isinstance(head, ImprovementHead)
    assert result.n_val == 80  # the paper's 20 % split
    assert result.n_train == 320
    assert result.val_pearson > 0.9
    assert result.val_mse < 0.2 * float(np.var(y))
    assert 1 <= result.best_epoch <= result.epochs_run <= 200
    pred = head.predict(x)
    assert pred.shape == (400,)
    assert pred.dtype == np.float64
    assert pearson(pred, y) > 0.9


def test_reported_metrics_are_on_the_held_out_split(fitted):
    head, result, x, y = fitted
    rng = np.random.default_rng(head.config.seed)
    val = rng.permutation(len(y))[: result.n_val]
    pred = head.predict(x[val])
    assert result.val_mse == pytest.approx(float(np.mean((pred - y[val]) ** 2)), rel=1e-4)
    assert result.val_pearson == pytest.approx(pearson(pred, y[val]), abs=1e-5)


def test_save_load_gives_identical_predictions_and_keeps_the_scaler(fitted, tmp_path):
    head, result, x, _ = fitted
    path = head.save(tmp_path / "head.pt")
    payload = torch.load(path, weights_only=True)
    assert payload["mean"].shape == (x.shape[1],)
    assert payload["std"].shape == (x.shape[1],)
    back = MLPImprovementHead.load(path)
    assert np.array_equal(back.predict(x), head.predict(x))  # raw features in, scaler applied inside
    assert back.result == result
    assert back.config == head.config


def test_same_seed_same_head():
    x, y = _synthetic(n=120, d=8, seed=1)
    config = ImprovementHeadConfig(max_epochs=15)
    a = MLPImprovementHead(config)
    b = MLPImprovementHead(config)
    assert a.fit(x, y) == b.fit(x, y)
    assert np.array_equal(a.predict(x), b.predict(x))


def test_fit_leaves_the_global_torch_rng_alone():
    x, y = _synthetic(n=60, d=4, seed=4)
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    MLPImprovementHead(ImprovementHeadConfig(max_epochs=3)).fit(x, y)
    assert torch.equal(torch.rand(3), expected)


def test_early_stopping_stops_on_noise():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(100, 16)).astype(np.float32)
    y = rng.normal(size=100).astype(np.float32)  # nothing to learn: validation MSE stops improving
    result = MLPImprovementHead(ImprovementHeadConfig(patience=5)).fit(x, y)
    assert result.epochs_run < 200
    assert result.epochs_run == result.best_epoch + 5


def test_constant_feature_dimensions_do_not_break_scaling():
    x, y = _synthetic(n=80, d=6, seed=3)
    x[:, 2] = 7.0
    head = MLPImprovementHead(ImprovementHeadConfig(max_epochs=5))
    head.fit(x, y)
    assert np.all(np.isfinite(head.predict(x)))


def test_bad_input_names_the_problem(tmp_path):
    head = MLPImprovementHead(ImprovementHeadConfig(max_epochs=2))
    with pytest.raises(VlasteerError, match="not trained"):
        head.predict(np.zeros((1, 4)))
    with pytest.raises(VlasteerError, match="one Δ̂ per row"):
        head.fit(np.zeros((5, 4)), np.zeros(4))
    with pytest.raises(VlasteerError, match="at least 2"):
        head.fit(np.zeros((1, 4)), np.zeros(1))
    with pytest.raises(VlasteerError, match="NaN"):
        head.fit(np.full((5, 4), np.nan), np.zeros(5))
    head.fit(np.random.default_rng(0).normal(size=(10, 4)), np.zeros(10))
    with pytest.raises(VlasteerError, match="d=3"):
        head.predict(np.zeros((2, 3)))
    with pytest.raises(VlasteerError, match="fit-head"):
        MLPImprovementHead.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(VlasteerError, match="not a readable"):
        MLPImprovementHead.load(tmp_path / "junk.pt")
    with pytest.raises(ConfigError, match="val_fraction"):
        ImprovementHeadConfig(val_fraction=0.0)
    with pytest.raises(ConfigError, match="dropout"):
        ImprovementHeadConfig(dropout=1.0)


def test_paper_defaults():
    c = ImprovementHeadConfig()
    assert (c.hidden, c.dropout, c.lr, c.weight_decay, c.max_epochs, c.val_fraction) == (
        64,
        0.1,
        1e-3,
        1e-3,
        200,
        0.2,
    )


def _contexts(n_ctx=24, rows=4, d=8, seed=5, learnable=True):
    """A tiny D_Δ: each context has its own feature centre and one Δ̂ that all its rows share, and its
    rows are near-identical (the o_0 of one context differ only by a little jitter). With
    ``learnable`` Δ̂ is a smooth function of the centre; otherwise it is noise unrelated to features."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_ctx, d))
    w = rng.normal(size=d) / np.sqrt(d)
    per_ctx = np.tanh(centres @ w) if learnable else rng.normal(size=n_ctx)
    x = np.repeat(centres, rows, axis=0) + rng.normal(0, 0.01, size=(n_ctx * rows, d))
    y = np.repeat(per_ctx, rows)
    ctx = np.repeat([f"task|ctx{i}" for i in range(n_ctx)], rows)
    return x.astype(np.float32), y.astype(np.float32), ctx


def test_group_split_keeps_every_validation_context_out_of_training():
    x, y, ctx = _contexts()
    head = MLPImprovementHead(ImprovementHeadConfig(max_epochs=5))
    result = head.fit(x, y, groups=ctx)
    assert result.split == "group"
    assert result.n_val == 20  # whole contexts of 4 rows until 20 % of 96 rows (≥ 19.2) is reached
    assert result.n_train + result.n_val == 96
    # without groups the paper's row split, the shipped head's, is unchanged
    plain = MLPImprovementHead(ImprovementHeadConfig(max_epochs=5))
    assert plain.fit(x, y).split == "row"
    again = MLPImprovementHead(ImprovementHeadConfig(max_epochs=5))
    assert again.fit(x, y, groups=None) == plain.result
    assert np.array_equal(again.predict(x), plain.predict(x))
    # a single group cannot be split by group: rows again
    assert (
        MLPImprovementHead(ImprovementHeadConfig(max_epochs=2)).fit(x, y, groups=["one"] * 96).split == "row"
    )
    with pytest.raises(VlasteerError, match="one group"):
        MLPImprovementHead().fit(x, y, groups=ctx[:5])


def test_group_split_validation_rows_have_no_training_twin():
    from vlasteer.improvement_head import _validation_split

    _, _, ctx = _contexts(n_ctx=30, rows=3)
    for seed in range(5):
        val, train, split = _validation_split(ctx.size, ImprovementHeadConfig(seed=seed), ctx)
        assert split == "group"
        assert set(ctx[val].tolist()).isdisjoint(ctx[train].tolist())


def test_leave_one_context_out_predicts_each_context_with_a_head_that_never_saw_it():
    from vlasteer.improvement_head import leave_one_context_out

    config = ImprovementHeadConfig(max_epochs=3)
    x, y, ctx = _contexts(n_ctx=4, rows=3, d=4)
    result = leave_one_context_out(x, y, ctx, config)
    pred = np.zeros(len(y))
    for name in np.unique(ctx):
        held = ctx == name
        head = MLPImprovementHead(config)
        head.fit(x[~held], y[~held], groups=ctx[~held])
        pred[held] = head.predict(x[held])
    assert result.pearson == pytest.approx(pearson(pred, y), abs=1e-6)
    assert result.mse == pytest.approx(float(np.mean((pred - y) ** 2)), rel=1e-5)
    means = [(pred[ctx == k].mean(), y[ctx == k].mean()) for k in np.unique(ctx)]
    assert result.context_pearson == pytest.approx(
        pearson(*map(np.array, zip(*means, strict=True))), abs=1e-6
    )
    assert (result.n_rows, result.n_contexts) == (12, 4)


@pytest.mark.slow
def test_leave_one_context_out_exposes_what_the_row_split_hides():
    """Δ̂ unrelated to the features: the row split's twins make the head look good, while the
    held-out contexts show it has learned nothing that transfers; a learnable Δ̂ does transfer."""
    from vlasteer.improvement_head import leave_one_context_out

    config = ImprovementHeadConfig(lr=3e-3, max_epochs=100)
    x, y, ctx = _contexts(n_ctx=20, rows=5, d=4, learnable=False)
    row = MLPImprovementHead(config).fit(x, y)
    noise = leave_one_context_out(x, y, ctx, config)
    assert (noise.n_contexts, noise.n_rows) == (20, 100)
    assert noise.pearson < 0.5
    assert row.val_pearson - noise.pearson > 0.3  # what the twins inflate
    assert noise.mse > 0.9 * float(np.var(y))  # no better than predicting the mean
    x, y, ctx = _contexts(n_ctx=20, rows=5, d=4, learnable=True)
    signal = leave_one_context_out(x, y, ctx, config)
    assert signal.pearson > 0.7
    assert signal.context_pearson > 0.7
    with pytest.raises(VlasteerError, match="at least 2 contexts"):
        leave_one_context_out(x, y, ["same"] * len(y), config)


def test_fit_head_reports_no_context_correlation_below_three_contexts():
    from vlasteer.phases.fit_head import context_validation

    x, y, _ = _contexts(n_ctx=2, rows=3, d=4)
    rows = [{"task": "t", "context": f"c{i // 3}"} for i in range(6)]
    out = context_validation(x, y, rows, ImprovementHeadConfig(max_epochs=2))
    assert out["n_contexts"] == 2
    assert "pearson" not in out
    assert "at least 3" in out["note"]
    rows = [{"task": "t", "context": f"c{i // 2}"} for i in range(6)]
    out = context_validation(x, y, rows, ImprovementHeadConfig(max_epochs=2))
    assert out["n_contexts"] == 3
    assert np.isfinite(out["context_pearson"])  # three context means: a real correlation
