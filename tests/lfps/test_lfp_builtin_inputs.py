"""The built-in LFP's inputs beyond the paper's: the robot's state (``state_dim`` > 0) and the previous line
(``history``). Each is read, taught, validated and saved.

Datasets whose images are one noise image for every row, and whose state or previous line alone says which
subtask is under way, are learnable with that input and not without it.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_lfp_builtin import SMALL  # the narrow model of the contract tests
from test_lfp_builtin import TARGETS
from test_lfp_builtin import TASK

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.language_policy import load
from vlasteer.lfp_io import PREVIOUS_LINE
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfps import new_policy
from vlasteer.lfps import train_lfp
from vlasteer.lfps.builtin import BuiltinLFP
from vlasteer.lfps.builtin_config import BuiltinLFPConfig


def state_cued(n: int = 16, size: int = 32) -> LanguageDataset:
    """Rows whose images carry no cue (one noise image for every row); state[:, 2] (the opening) says the subtask."""
    rng = np.random.default_rng(0)
    phase = np.arange(n) % 2
    agent = np.repeat(rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8), n, axis=0)
    wrist = np.repeat(rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8), n, axis=0)
    state = rng.normal(0, 0.1, (n, 6)).astype(np.float32)
    state[:, 2] = 1.0 - phase  # open while picking, closed while carrying
    return LanguageDataset(agent, wrist, [TASK] * n, [TARGETS[p] for p in phase], state=state)


TRAIN = TrainConfig(learning_rate=3e-3, batch_size=8, epochs=100)
"""200 steps: past the plateau where the loss only knows the two lines share their start."""


@pytest.mark.slow
def test_the_state_token_teaches_what_the_images_cannot():
    ds = state_cued()
    obs, tasks = ds.observations(range(4)), list(ds.task[:4])
    with_state = BuiltinLFP(dataclasses.replace(SMALL, state_dim=6))
    with_state.train(ds, TRAIN, progress=False)
    assert with_state.generate(obs, tasks) == [ds.target[i] for i in range(4)]
    images_only = BuiltinLFP(SMALL)
    images_only.train(ds, TRAIN, progress=False)
    said = images_only.generate(obs, tasks)
    assert len(set(said)) == 1  # identical inputs, one line: it cannot tell the subtasks apart


def test_features_read_the_state_and_an_images_only_lfp_ignores_it():
    ds = state_cued(4)
    obs, tasks = ds.observations(range(4)), list(ds.task)
    f = BuiltinLFP(dataclasses.replace(SMALL, state_dim=6)).features(obs, tasks)
    assert f.shape == (4, SMALL.d_model)
    assert not np.allclose(f[0], f[1])  # same images, different state
    plain = BuiltinLFP(SMALL)
    without = {k: v for k, v in obs.items() if k != "state"}
    np.testing.assert_array_equal(plain.features(obs, tasks), plain.features(without, tasks))


@pytest.mark.slow
def test_generate_after_features_does_not_reuse_an_encoding_of_another_state():
    """The gate's ``features(o_0)`` encoding is shared with ``generate`` only for rows with the same state."""
    lfp = BuiltinLFP(dataclasses.replace(SMALL, state_dim=6))
    lfp.train(state_cued(), TRAIN, progress=False)
    ds = state_cued(2)
    obs, tasks = ds.observations([0, 1]), list(ds.task)
    lfp.features(obs, tasks)
    flipped = dict(obs, state=obs["state"][::-1].copy())
    assert lfp.generate(flipped, tasks) == [ds.target[1], ds.target[0]]


def test_missing_or_malformed_state_names_the_problem_and_the_fix():
    lfp = BuiltinLFP(dataclasses.replace(SMALL, state_dim=6))
    obs = state_cued(3).observations(range(3))
    images = {k: obs[k] for k in ("agent_image", "wrist_image")}
    with pytest.raises(VlasteerError, match=r"no 'state'.*sft.proprio"):
        lfp.generate(images, [TASK] * 3)
    with pytest.raises(VlasteerError, match=r"must be \(3, 6\)"):
        lfp.features(dict(images, state=np.zeros((3, 7), np.float32)), [TASK] * 3)
    with pytest.raises(VlasteerError, match="NaN"):
        lfp.generate(dict(images, state=np.full((3, 6), np.nan, np.float32)), [TASK] * 3)
    with pytest.raises(ConfigError, match="state_dim must be >= 0"):
        BuiltinLFPConfig(state_dim=-1)
    with pytest.raises(ConfigError, match="reads images and the task only"):
        new_policy("qwen3vl", state_dim=6)


def test_a_saved_lfp_keeps_its_state_dim_and_old_checkpoints_load_as_images_only(tmp_path):
    ds = state_cued(8)
    train_lfp(ds, tmp_path / "lfp", TrainConfig(max_steps=2, batch_size=4), state_dim=6, progress=False)
    back = load(tmp_path / "lfp", device="cpu")
    assert back.config.state_dim == 6
    assert len(back.generate(ds.observations(range(2)), [TASK] * 2)) == 2
    path = BuiltinLFP(SMALL).save(tmp_path / "old")
    manifest = json.loads((path / "lfp.json").read_text())
    manifest["config"].pop("state_dim")  # written before the setting existed
    (path / "lfp.json").write_text(json.dumps(manifest))
    assert load(path, device="cpu").config.state_dim == 0


def test_a_dataset_keeps_its_state_through_save_subset_and_concat(tmp_path):
    ds = state_cued(6)
    back = LanguageDataset.load(ds.save(tmp_path / "D.npz"))
    np.testing.assert_array_equal(back.state, ds.state)
    assert back.fingerprint() == ds.fingerprint()
    np.testing.assert_array_equal(ds.subset([4, 1]).state, ds.state[[4, 1]])
    both = LanguageDataset.concat([ds, ds.subset([0])])
    assert both.state.shape == (7, 6)
    assert LanguageDataset.concat([ds, dataclasses.replace(ds, state=None)]).state is None
    images_only = dataclasses.replace(ds, state=None)
    assert "state" not in images_only.observations([0])
    assert images_only.fingerprint() != ds.fingerprint()
    rows = [
        {
            "agent_image": ds.agent_image[i],
            "wrist_image": ds.wrist_image[i],
            "task": TASK,
            "target": ds.target[i],
            "state": ds.state[i],
        }
        for i in range(3)
    ]
    np.testing.assert_array_equal(LanguageDataset.from_rows(rows).state, ds.state[:3])
    with pytest.raises(VlasteerError, match=r"state must have shape \(6, D\)"):
        dataclasses.replace(ds, state=np.zeros((5, 6)))
    with pytest.raises(VlasteerError, match="state lengths"):
        LanguageDataset.concat([ds, dataclasses.replace(ds, state=np.zeros((6, 3)))])


def history_cued(n: int = 16, size: int = 32) -> LanguageDataset:
    """One noise image for every row; the previous line says the subtask: none yet -> pick, after pick -> put."""
    ds = state_cued(n, size)
    previous = ["" if ds.target[i] == TARGETS[0] else TARGETS[0] for i in range(n)]
    return dataclasses.replace(ds, state=None, previous=previous)


@pytest.mark.slow
def test_the_previous_line_teaches_what_the_images_cannot():
    ds = history_cued()
    obs, tasks = ds.observations(range(4)), list(ds.task[:4])
    assert list(obs[PREVIOUS_LINE]) == ["", TARGETS[0], "", TARGETS[0]]
    with_history = BuiltinLFP(dataclasses.replace(SMALL, history=True))
    with_history.train(ds, TRAIN, progress=False)
    assert with_history.generate(obs, tasks) == [ds.target[i] for i in range(4)]
    # a missing previous line is the first step of an episode, as for the gate's o_0
    assert (
        with_history.generate({k: v for k, v in obs.items() if k != PREVIOUS_LINE}, tasks) == [TARGETS[0]] * 4
    )
    images_only = BuiltinLFP(SMALL)
    images_only.train(ds, TRAIN, progress=False)
    assert len(set(images_only.generate(obs, tasks))) == 1


def test_a_malformed_previous_line_is_refused_and_history_is_saved(tmp_path):
    ds = history_cued(4)
    obs = ds.observations(range(4))
    lfp = BuiltinLFP(dataclasses.replace(SMALL, history=True))
    with pytest.raises(VlasteerError, match=r"must be \(4,\) strings"):
        lfp.generate(dict(obs, previous_line=np.zeros(4)), [TASK] * 4)
    with pytest.raises(VlasteerError, match=r"must be \(4,\) strings"):
        lfp.generate(dict(obs, previous_line=np.array(["a", "b"])), [TASK] * 4)
    features = lfp.features(obs, [TASK] * 4)
    assert not np.allclose(features[0], features[1])  # same images, different previous line
    assert load(lfp.save(tmp_path / "lfp"), device="cpu").config.history is True
    with pytest.raises(ConfigError, match="reads images and the task only"):
        new_policy("qwen3vl", history=True)


def test_a_dataset_keeps_its_previous_lines_through_save_subset_and_concat(tmp_path):
    ds = history_cued(6)
    back = LanguageDataset.load(ds.save(tmp_path / "D.npz"))
    assert back.previous == ds.previous
    assert back.fingerprint() == ds.fingerprint()
    assert ds.subset([1, 0]).previous == (ds.previous[1], ds.previous[0])
    assert LanguageDataset.concat([ds, ds]).previous == ds.previous * 2
    assert LanguageDataset.concat([ds, dataclasses.replace(ds, previous=None)]).previous is None
    assert dataclasses.replace(ds, previous=None).fingerprint() != ds.fingerprint()
    with pytest.raises(VlasteerError, match="previous lines"):
        dataclasses.replace(ds, previous=["a"])


def test_history_dropout_hides_previous_lines_in_training_only():
    ds = history_cued(8)
    obs, tasks, targets = ds.observations(range(8)), list(ds.task), list(ds.target)
    lfp = BuiltinLFP(dataclasses.replace(SMALL, history=True, history_dropout=0.5))
    lfp.extend_output_vocabulary(targets)
    lfp.set_training(True)
    torch = pytest.importorskip("torch")
    with torch.no_grad():
        losses = {round(float(lfp.loss(obs, tasks, targets)[0]), 6) for _ in range(6)}
    assert len(losses) > 1  # which rows are hidden changes from step to step (SMALL has no other dropout)
    lfp.set_training(False)
    with torch.no_grad():
        assert len({round(float(lfp.loss(obs, tasks, targets)[0]), 6) for _ in range(3)}) == 1
    with pytest.raises(ConfigError, match=r"history_dropout must be in \[0, 1\)"):
        BuiltinLFPConfig(history_dropout=1.0)


def test_an_lfp_that_reads_neither_trains_the_same_on_a_dataset_that_records_both(tmp_path):
    """D_nar records states and previous lines for every run; the default LFP's training must not change."""
    ds = dataclasses.replace(state_cued(8), previous=list(history_cued(8).previous))
    plain = dataclasses.replace(ds, state=None, previous=None)
    train = TrainConfig(max_steps=3, batch_size=4)
    for name, data in (("with", ds), ("without", plain)):
        train_lfp(data, tmp_path / name, train, progress=False)
    a = load(tmp_path / "with", device="cpu").net.state_dict()
    b = load(tmp_path / "without", device="cpu").net.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert bool((a[key] == b[key]).all()), key
