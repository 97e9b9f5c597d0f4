"""Random-shift augmentation of the built-in LFP's views (``augment_shift``): it acts in training only, each
row gets its own shift of at most the configured pixels with edge pixels repeated, a killed run resumes to
the same weights, and the setting is saved, validated and named in the report's notes."""

from __future__ import annotations

import dataclasses
import itertools
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_lfp_builtin import SMALL  # the narrow model of the contract tests
from test_lfp_builtin import cue_dataset

from vlasteer.errors import ConfigError
from vlasteer.language_policy import load
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfps import new_policy
from vlasteer.lfps.builtin import BuiltinLFP
from vlasteer.lfps.builtin_config import BuiltinLFPConfig
from vlasteer.lfps.builtin_net import ViewEncoder
from vlasteer.lfps.builtin_net import random_shift
from vlasteer.phases.experiments.e1_success import lfp_notes
from vlasteer.phases.schema import SFTConfig

SHIFTED = dataclasses.replace(SMALL, augment_shift=4)
STEPS = TrainConfig(learning_rate=1e-3, batch_size=4, max_steps=2, checkpoint_every=1)


def test_each_row_moves_by_its_own_offset_of_at_most_pad_with_edges_repeated():
    torch.manual_seed(0)
    x = torch.rand(16, 3, 12, 12)
    out = random_shift(x, 2)
    assert out.shape == x.shape
    padded = F.pad(x, (2, 2, 2, 2), mode="replicate")
    offsets = []
    for i in range(len(x)):
        found = [
            (dy, dx)
            for dy, dx in itertools.product(range(5), range(5))
            if torch.equal(out[i], padded[i, :, dy : dy + 12, dx : dx + 12])
        ]
        assert found, f"row {i} is not a shift of its input by at most 2 pixels"
        offsets.append(found[0])
    assert len(set(offsets)) > 1  # per row, not one shift for the batch


def test_the_encoder_shifts_in_training_only():
    torch.manual_seed(0)
    shifted = ViewEncoder(16, 32, augment_shift=4)
    plain = ViewEncoder(16, 32)
    plain.load_state_dict(shifted.state_dict())
    images = torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8)
    shifted.train()
    assert not torch.equal(shifted(images), shifted(images))
    shifted.eval()
    plain.eval()
    torch.testing.assert_close(shifted(images), plain(images), rtol=0, atol=0)


def test_training_with_shifts_changes_the_weights_and_inference_reads_the_frames_as_they_are(tmp_path):
    ds = cue_dataset(8)
    obs, tasks = ds.observations(range(4)), list(ds.task[:4])
    shifted = BuiltinLFP(SHIFTED)
    shifted.train(ds, STEPS, progress=False)
    plain = BuiltinLFP(SMALL)
    plain.train(ds, STEPS, progress=False)
    assert not np.array_equal(shifted.features(obs, tasks), plain.features(obs, tasks))
    # the trained weights under a config that never shifts give the same outputs: inference does not shift
    same = BuiltinLFP(dataclasses.replace(SHIFTED, augment_shift=0, output_ids=shifted.config.output_ids))
    same.load_trainable_state(shifted.trainable_state())
    np.testing.assert_array_equal(same.features(obs, tasks), shifted.features(obs, tasks))
    assert same.generate(obs, tasks) == shifted.generate(obs, tasks)


def test_a_killed_run_with_shifts_resumes_to_the_same_weights(tmp_path):
    ds = cue_dataset(8)
    ref = BuiltinLFP(SHIFTED)
    ref.train(ds, STEPS, progress=False)
    BuiltinLFP(SHIFTED).train(
        ds, dataclasses.replace(STEPS, max_steps=1), checkpoint_dir=tmp_path, progress=False
    )
    again = BuiltinLFP(SHIFTED)
    assert again.train(ds, STEPS, checkpoint_dir=tmp_path, progress=False).resumed_from == 1
    obs = ds.observations(range(4))
    np.testing.assert_array_equal(
        again.features(obs, list(ds.task[:4])), ref.features(obs, list(ds.task[:4]))
    )


def test_the_setting_is_saved_validated_and_named_in_the_report(tmp_path):
    path = BuiltinLFP(SHIFTED).save(tmp_path / "lfp")
    assert load(path, device="cpu").config.augment_shift == 4
    manifest = json.loads((path / "lfp.json").read_text())
    manifest["config"].pop("augment_shift")  # written before the setting existed
    (path / "lfp.json").write_text(json.dumps(manifest))
    assert load(path, device="cpu").config.augment_shift == 0
    with pytest.raises(ConfigError, match=r"augment_shift must be in \[0, image_size / 4 = 16\]"):
        BuiltinLFPConfig(augment_shift=17)
    with pytest.raises(ConfigError, match="augment_shift must be in"):
        BuiltinLFPConfig(augment_shift=-1)
    with pytest.raises(ConfigError, match="augment_shift 0"):
        new_policy("qwen3vl", augment_shift=4)
    with pytest.raises(ConfigError, match=r"sft\.augment_shift is for the builtin LFP"):
        SFTConfig(backend="qwen3vl", augment_shift=4)
    with pytest.raises(ConfigError, match=r"sft\.augment_shift must be >= 0"):
        SFTConfig(augment_shift=-2)
    assert lfp_notes(SFTConfig()) == []
    (note,) = lfp_notes(SFTConfig(augment_shift=4))
    assert "up to 4 pixels" in note
    cosine = SFTConfig(train=dataclasses.replace(SFTConfig().train, schedule="cosine"))
    (note,) = lfp_notes(cosine)
    assert "cosine schedule in SFT and a constant one" in note
