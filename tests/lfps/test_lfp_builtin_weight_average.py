"""Weight averaging of the built-in LFP (``TrainConfig.weight_average``): the pipeline's flags reach both
training configs, a trained and saved model is the average rather than its last step, and the report's
notes name the setting. The averaging arithmetic and its resume are tested in tests/test_language_policy.py."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_lfp_builtin import SMALL  # the narrow model of the contract tests
from test_lfp_builtin import cue_dataset

from vlasteer.config import parse
from vlasteer.language_policy import load
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfps.builtin import BuiltinLFP
from vlasteer.phases.experiments.e1_success import lfp_notes
from vlasteer.phases.schema import PipelineConfig
from vlasteer.phases.schema import SFTConfig

STEPS = TrainConfig(learning_rate=3e-3, batch_size=4, epochs=3, checkpoint_every=3)


def test_the_pipeline_flags_set_the_decay_of_both_training_configs():
    cfg = parse(
        PipelineConfig,
        ["--sft.train.weight-average", "0.98", "--sft.onpolicy-train.weight-average", "0.9"],
        prog="t",
        description="d",
    )
    assert cfg.sft.train.weight_average == 0.98
    assert cfg.sft.onpolicy_train.weight_average == 0.9
    assert PipelineConfig().sft.train.weight_average == 0.0  # off by default
    with pytest.raises(SystemExit):
        parse(PipelineConfig, ["--sft.train.weight-average", "1.5"], prog="t", description="d")


def test_a_trained_and_saved_lfp_is_its_weight_average_not_its_last_step(tmp_path):
    ds = cue_dataset(8)
    obs, tasks = ds.observations(range(4)), list(ds.task[:4])
    last = BuiltinLFP(SMALL)
    last.train(ds, STEPS, progress=False)
    averaged = BuiltinLFP(SMALL)
    averaged.train(ds, dataclasses.replace(STEPS, weight_average=0.9), progress=False)
    assert not np.allclose(averaged.features(obs, tasks), last.features(obs, tasks))

    reloaded = load(averaged.save(tmp_path / "lfp"), device="cpu")
    np.testing.assert_array_equal(reloaded.features(obs, tasks), averaged.features(obs, tasks))

    resumed = BuiltinLFP(SMALL)  # stopped half-way (its checkpoint at step 3), then resumed
    half = dataclasses.replace(STEPS, weight_average=0.9, max_steps=3)
    BuiltinLFP(SMALL).train(ds, half, checkpoint_dir=tmp_path / "ckpt", progress=False)
    report = resumed.train(
        ds, dataclasses.replace(STEPS, weight_average=0.9), checkpoint_dir=tmp_path / "ckpt", progress=False
    )
    assert report.resumed_from == 3
    np.testing.assert_array_equal(resumed.features(obs, tasks), averaged.features(obs, tasks))


def test_the_report_names_the_setting_when_it_is_on():
    assert lfp_notes(SFTConfig()) == []
    on = SFTConfig(train=dataclasses.replace(SFTConfig().train, weight_average=0.98))
    (note,) = lfp_notes(on)
    assert "moving average of its weights" in note
    assert "decay 0.98 in SFT, 0 in the on-policy rounds" in note
