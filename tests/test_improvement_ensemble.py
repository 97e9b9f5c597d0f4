"""The head ensemble (``head.ensemble``): ψ = mean − spread · sd over K heads, saved and loaded like one head."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.improvement_ensemble import EnsembleImprovementHead
from vlasteer.improvement_ensemble import load_head
from vlasteer.improvement_ensemble import new_head
from vlasteer.improvement_head import MLPImprovementHead
from vlasteer.improvement_head_config import ImprovementHeadConfig


def _data(n=300, d=8, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)).astype(np.float32)
    y = (0.5 * x[:, 0] - 0.3 * x[:, 1] + 0.05 * rng.normal(size=n)).astype(np.float32)
    return x, y


@pytest.fixture(scope="module")
def ensemble():
    x, y = _data()
    head = new_head(ImprovementHeadConfig(ensemble=4, ensemble_spread=2.0, max_epochs=40, seed=7))
    head.fit(x, y)
    return head, x, y


def test_one_head_is_the_paper_s_head_and_k_heads_an_ensemble_on_consecutive_seeds(ensemble):
    assert type(new_head(ImprovementHeadConfig())) is MLPImprovementHead
    head, _, _ = ensemble
    assert isinstance(head, EnsembleImprovementHead)
    assert [m.config.seed for m in head.members] == [7, 8, 9, 10]
    assert all(m.config.ensemble == 1 for m in head.members)


def test_score_is_the_members_mean_minus_spread_standard_deviations(ensemble):
    head, x, _ = ensemble
    p = np.stack([m.predict(x) for m in head.members])
    np.testing.assert_allclose(head.predict(x), p.mean(0) - 2.0 * p.std(0), rtol=0, atol=1e-12)
    assert np.all(p.std(0) > 0)  # different seeds: the heads differ, so the spread lowers ψ
    assert np.all(head.predict(x) < p.mean(0))


def test_the_score_falls_where_the_heads_disagree_off_their_training_data(ensemble):
    head, x, _ = ensemble
    far = x[:50] + 12.0 * np.sign(x[:50])  # the same directions, far outside the training cloud
    p_near = np.stack([m.predict(x[:50]) for m in head.members])
    p_far = np.stack([m.predict(far) for m in head.members])
    assert np.median(p_far.std(0)) > 3 * np.median(p_near.std(0))


def test_save_and_load_round_trip_both_kinds(ensemble, tmp_path):
    head, x, _ = ensemble
    loaded = load_head(head.save(tmp_path / "ens.pt"))
    assert isinstance(loaded, EnsembleImprovementHead)
    assert loaded.config == head.config
    np.testing.assert_array_equal(loaded.predict(x), head.predict(x))
    single = MLPImprovementHead(ImprovementHeadConfig(max_epochs=5))
    single.fit(*_data(n=60))
    again = load_head(single.save(tmp_path / "one.pt"))
    assert type(again) is MLPImprovementHead
    np.testing.assert_array_equal(again.predict(x), single.predict(x))


def test_bad_configs_and_files_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="ensemble must be at least 1"):
        ImprovementHeadConfig(ensemble=0)
    with pytest.raises(ConfigError, match="ensemble_spread"):
        ImprovementHeadConfig(ensemble=3, ensemble_spread=-1.0)
    with pytest.raises(VlasteerError, match="not trained"):
        EnsembleImprovementHead(ImprovementHeadConfig(ensemble=2)).predict(np.zeros((1, 8)))
    with pytest.raises(VlasteerError, match="no improvement head"):
        load_head(tmp_path / "missing.pt")
    import torch

    torch.save({"format": "something/else"}, tmp_path / "foreign.pt")
    with pytest.raises(VlasteerError, match="improvement_head_ensemble/1"):
        load_head(tmp_path / "foreign.pt")


def test_constant_targets_give_a_nan_validation_pearson_without_a_warning():
    """Every member's validation Pearson is undefined on constant Δ̂ (a small run where every label is 0):
    the ensemble reports NaN, as one head does, and numpy's empty-slice warning does not reach the user."""
    import warnings

    x, _ = _data(n=60)
    head = new_head(ImprovementHeadConfig(ensemble=2, max_epochs=3, seed=0))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        result = head.fit(x, np.zeros(60, dtype=np.float32))
    assert np.isnan(result.val_pearson)
    assert np.isfinite(result.val_mse)
