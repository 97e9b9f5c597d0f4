"""The improvement head: fits a known function, reports honest validation numbers, round-trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.improvement_head import ImprovementHead
from vlasteer.improvement_head import ImprovementHeadConfig
from vlasteer.improvement_head import MLPImprovementHead
from vlasteer.improvement_head import pearson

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
