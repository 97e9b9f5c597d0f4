"""The built-in LFP's output layer scores the tokens it was trained to say (``output_vocabulary="trained"``)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.language_policy import LanguageDataset
from vlasteer.language_policy import TrainConfig
from vlasteer.language_policy import load
from vlasteer.lfps import new_policy
from vlasteer.lfps.builtin import BuiltinLFP
from vlasteer.lfps.builtin import BuiltinLFPConfig

SMALL = BuiltinLFPConfig(
    d_model=32,
    num_heads=2,
    encoder_layers=1,
    decoder_layers=1,
    ff_dim=64,
    image_size=32,
    max_target_tokens=12,
    dropout=0.0,
)
TASK = "put the green cube in the blue basket"


def dataset(targets: tuple[str, ...], n: int = 16) -> LanguageDataset:
    """Images whose brightness says which target is under way."""
    rng = np.random.default_rng(0)
    phase = np.arange(n) % len(targets)
    agent = (rng.integers(0, 40, (n, 32, 32, 3)) + phase[:, None, None, None] * 100).astype(np.uint8)
    wrist = rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8)
    return LanguageDataset(agent, wrist, [TASK] * n, [targets[p] for p in phase])


def tokens_of(lfp: BuiltinLFP, texts) -> set[int]:
    return {i for row in lfp.tokenizer.encode(list(texts), 32) for i in row}


def test_training_scores_exactly_the_targets_tokens_and_says_only_those():
    lfp = BuiltinLFP(SMALL)
    assert lfp.net.out_ids is None  # nothing trained yet: the whole vocabulary
    ds = dataset(("pick up the green cube", "put the green cube in the blue basket"))
    lfp.train(ds, TrainConfig(learning_rate=3e-3, batch_size=8, max_steps=3), progress=False)
    expected = sorted(tokens_of(lfp, ds.target) | {lfp.tokenizer.eos_id})
    assert list(lfp.config.output_ids) == expected
    said = lfp.decode_tokens(ds.observations(range(4)), list(ds.task[:4])).tokens
    assert {i for row in said for i in row} <= set(expected)


def test_a_second_training_on_new_words_extends_the_vocabulary_so_rft_can_say_them(tmp_path):
    # RFT trains from π^SFT on rewrites SFT never saw: their words must become sayable, the old ones stay
    lfp = BuiltinLFP(SMALL)
    sft = dataset(("pick up the green cube",))
    lfp.train(sft, TrainConfig(learning_rate=3e-3, batch_size=8, max_steps=2), progress=False)
    before = set(lfp.config.output_ids)
    rft = dataset(("grasp the emerald block",))
    with pytest.raises(VlasteerError, match="outside the LFP's output vocabulary"):
        lfp.loss(rft.observations(range(2)), list(rft.task[:2]), list(rft.target[:2]))
    lfp.train(rft, TrainConfig(learning_rate=3e-3, batch_size=8, max_steps=2), progress=False)
    assert set(lfp.config.output_ids) == before | tokens_of(lfp, rft.target)
    loss, n = lfp.loss(rft.observations(range(2)), list(rft.task[:2]), list(rft.target[:2]))
    assert np.isfinite(float(loss.detach()))
    assert n > 0
    # the vocabulary travels with the checkpoint
    back = load(lfp.save(tmp_path / "lfp"), device="cpu")
    assert back.config.output_ids == lfp.config.output_ids
    obs = rft.observations(range(3))
    assert back.generate(obs, [TASK] * 3) == lfp.generate(obs, [TASK] * 3)


def test_the_trained_vocabulary_gives_the_same_argmax_as_the_whole_table_where_the_rest_is_masked():
    # the output positions are the embedding rows of output_ids, ascending: the same logits as the whole
    # table restricted to them, so a decode is the full-vocabulary decode with every other token banned
    texts = ["pick up the green cube", "open the drawer", "place it on the plate"]
    trained = new_policy("builtin", device="cpu", seed=0, vocabulary=texts)
    full = BuiltinLFP(dataclasses.replace(trained.config, output_vocabulary="full", output_ids=()))
    full.net.load_state_dict(trained.net.state_dict())
    allowed = set(trained.config.output_ids)
    full._banned[[i for i in range(full.tokenizer.vocab_size) if i not in allowed]] = True
    rng = np.random.default_rng(2)
    obs = {k: rng.integers(0, 256, (24, 64, 64, 3), dtype=np.uint8) for k in ("agent_image", "wrist_image")}
    tasks = [TASK] * 24
    assert trained.decode_tokens(obs, tasks).tokens == full.decode_tokens(obs, tasks).tokens
    assert {i for row in trained.decode_tokens(obs, tasks).tokens for i in row} <= allowed


def test_checkpoints_written_before_the_setting_load_with_the_whole_vocabulary(tmp_path):
    lfp = BuiltinLFP(dataclasses.replace(SMALL, output_vocabulary="full"))
    path = lfp.save(tmp_path / "old")
    manifest = json.loads((path / "lfp.json").read_text())
    for key in ("output_vocabulary", "output_ids"):
        manifest["config"].pop(key)
    (path / "lfp.json").write_text(json.dumps(manifest))
    back = load(path, device="cpu")
    assert back.config.output_vocabulary == "full"
    assert back.net.out_ids is None
    rng = np.random.default_rng(3)
    obs = {k: rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8) for k in ("agent_image", "wrist_image")}
    assert back.generate(obs, [TASK] * 5) == lfp.generate(obs, [TASK] * 5)


def test_bad_vocabulary_settings_name_the_fix():
    with pytest.raises(ConfigError, match="ascending"):
        BuiltinLFPConfig(output_ids=(5, 3))
    with pytest.raises(ConfigError, match="only for output_vocabulary='trained'"):
        BuiltinLFPConfig(output_vocabulary="full", output_ids=(3, 102))
    with pytest.raises(ConfigError, match="copy=True needs output_vocabulary='full'"):
        BuiltinLFPConfig(copy=True)
    with pytest.raises(ConfigError, match="end token"):
        BuiltinLFP(dataclasses.replace(SMALL, output_ids=(2000, 2001)))
    with pytest.raises(ConfigError, match="control token"):
        BuiltinLFP(dataclasses.replace(SMALL, output_ids=(0, 102)))  # [PAD]
