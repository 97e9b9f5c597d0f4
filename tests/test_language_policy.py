"""The LFP seam: clean one-line output, the training dataset file, the config, and the shared training loop.

The loop is driven here by a tiny linear "LFP" so that its bookkeeping (data order, resume,
checkpoint pruning, refusal to resume on other data) is checked exactly and quickly; the backends'
own tests drive it with the real models.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import VlasteerError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.language_dataset import dataset_path
from vlasteer.language_dataset import load_run_dataset
from vlasteer.language_policy import load
from vlasteer.lfp_io import MAX_LINE_CHARS
from vlasteer.lfp_io import check_inputs
from vlasteer.lfp_io import clean_line
from vlasteer.lfp_train_config import TRAIN_PRESETS
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfp_train_config import train_preset
from vlasteer.lfp_training import _resume_key
from vlasteer.lfp_training import fit
from vlasteer.lfp_training import learning_rate


def make_dataset(n: int = 12, size: int = 16, seed: int = 0) -> LanguageDataset:
    rng = np.random.default_rng(seed)
    return LanguageDataset(
        agent_image=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        wrist_image=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        task=["put the cube in the basket"] * n,
        target=[f"step {i % 3}" for i in range(n)],
        episode=np.arange(n) // 4,
        step=np.arange(n) % 4,
    )


class LinearLFP:
    """A fake Trainable: predicts a class id (the digit in the target) from mean image colour."""

    def __init__(self, fail_at_call: int | None = None) -> None:
        torch.manual_seed(0)
        self.net = torch.nn.Linear(6, 3)
        self.calls = 0
        self.fail_at_call = fail_at_call
        self.rows_seen: list[list[str]] = []

    @property
    def device(self):
        return torch.device("cpu")

    def trainable_parameters(self):
        return list(self.net.parameters())

    def set_training(self, training: bool) -> None:
        self.net.train(training)

    def trainable_state(self):
        return dict(self.net.state_dict())

    def load_trainable_state(self, state) -> None:
        self.net.load_state_dict(dict(state))

    def loss(self, observations, tasks, targets):
        self.calls += 1
        if self.fail_at_call is not None and self.calls == self.fail_at_call:
            raise KeyboardInterrupt  # what a kill looks like from inside the loop
        self.rows_seen.append(list(targets))
        x = torch.cat(
            [
                torch.from_numpy(observations[k]).float().mean((1, 2)) / 255
                for k in ("agent_image", "wrist_image")
            ],
            1,
        )
        y = torch.tensor([int(t.split()[-1]) for t in targets])
        return torch.nn.functional.cross_entropy(self.net(x), y), len(targets)


# ---------------------------------------------------------------------------------------------------


def test_clean_line_is_one_prompt_safe_line():
    assert clean_line("  pick_up the\ncube\t now \r\n") == "pick up the cube now"
    long = " ".join(["word"] * 100)
    cut = clean_line(long)
    assert len(cut) <= MAX_LINE_CHARS
    assert cut.endswith("word")  # cut at a word boundary, not mid-word
    assert len(clean_line("x" * 500)) == MAX_LINE_CHARS  # no boundary: hard cut, never empty


def test_check_inputs_names_the_problem():
    obs = {"agent_image": np.zeros((2, 8, 8, 3), np.uint8), "wrist_image": np.zeros((2, 8, 8, 3), np.uint8)}
    check_inputs(obs, ["a", "b"])
    with pytest.raises(VlasteerError, match="wrist_image"):
        check_inputs({"agent_image": obs["agent_image"]}, ["a", "b"])
    with pytest.raises(VlasteerError, match="uint8"):
        check_inputs({**obs, "agent_image": obs["agent_image"].astype(np.float32)}, ["a", "b"])
    with pytest.raises(VlasteerError, match="batch sizes"):
        check_inputs(obs, ["a"])
    with pytest.raises(VlasteerError, match="single string"):
        check_inputs(obs, "ab")


def test_dataset_round_trips_through_npz_readable_by_numpy(tmp_path):
    ds = make_dataset()
    path = ds.save(dataset_path(tmp_path, "nar"))
    assert path == tmp_path / "datasets" / "D_nar.npz"
    with np.load(path, allow_pickle=False) as z:  # readable without vlasteer
        assert z["target"][1] == "step 1"
    back = load_run_dataset(tmp_path, "nar")
    assert back.target == ds.target
    assert back.task == ds.task
    np.testing.assert_array_equal(back.agent_image, ds.agent_image)
    np.testing.assert_array_equal(back.episode, ds.episode)
    assert back.fingerprint() == ds.fingerprint()
    both = LanguageDataset.concat([ds, back.subset([0, 1])])
    assert len(both) == len(ds) + 2


def test_dataset_rejects_bad_rows(tmp_path):
    ds = make_dataset(2)
    with pytest.raises(VlasteerError, match="target 1"):
        LanguageDataset(ds.agent_image, ds.wrist_image, ds.task, ["ok", " \n"])
    with pytest.raises(VlasteerError, match="targets"):
        LanguageDataset(ds.agent_image, ds.wrist_image, ds.task, ["ok"])
    with pytest.raises(VlasteerError, match="vlasteer narrate"):
        LanguageDataset.load(tmp_path / "missing.npz")


def test_train_config_validates_and_presets_match_the_paper():
    with pytest.raises(ConfigError, match="learning_rate"):
        TrainConfig(learning_rate=0)
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig(batch_size=0)
    sft, rft = TRAIN_PRESETS["sft"], TRAIN_PRESETS["rft"]
    assert (sft.learning_rate, sft.weight_decay, sft.batch_size, sft.epochs) == (1e-5, 0.01, 1, 1)
    assert (rft.learning_rate, rft.weight_decay, rft.batch_size, rft.epochs) == (1e-5, 0.0, 1, 1)
    assert TRAIN_PRESETS["debug"].total_steps(1000) == 2
    assert train_preset("qwen3vl", "rft") == rft
    assert train_preset("builtin", "sft") == TRAIN_PRESETS["builtin-sft"]
    with pytest.raises(UnknownNameError, match="rft"):
        train_preset("builtin", "rtf")
    assert TrainConfig(batch_size=5, epochs=2).total_steps(12) == 6


def test_fit_visits_every_row_once_per_epoch_and_loss_falls():
    ds = make_dataset(12)
    model = LinearLFP()
    summary = fit(model, ds, TrainConfig(learning_rate=0.1, batch_size=4, epochs=30), progress=False)
    assert summary.steps == 90
    assert len(summary.losses) == 90
    first_epoch = sorted(t for rows in model.rows_seen[:3] for t in rows)
    assert first_epoch == sorted(ds.target)
    assert np.mean(summary.losses[-3:]) < np.mean(summary.losses[:3])


def test_fit_resumes_after_a_kill_to_the_same_weights(tmp_path):
    ds = make_dataset(12)
    cfg = TrainConfig(learning_rate=0.05, batch_size=3, epochs=2, checkpoint_every=2)
    ref = LinearLFP()
    fit(ref, ds, cfg, progress=False)

    killed = LinearLFP(fail_at_call=6)  # dies inside step 6, after checkpoints at steps 2 and 4
    with pytest.raises(KeyboardInterrupt):
        fit(killed, ds, cfg, checkpoint_dir=tmp_path, progress=False)
    resumed = LinearLFP()
    summary = fit(resumed, ds, cfg, checkpoint_dir=tmp_path, progress=False)
    assert summary.resumed_from == 4
    assert len(summary.losses) == summary.steps == 8
    assert len(resumed.rows_seen) == 4  # only the steps that were not done yet
    for k, v in ref.net.state_dict().items():
        torch.testing.assert_close(resumed.net.state_dict()[k], v, rtol=0, atol=0)
    assert len(list(tmp_path.glob("step_*"))) == cfg.keep_checkpoints


def test_fit_trains_on_its_threads_restores_the_caller_s_and_resumes_across_thread_counts(tmp_path):
    """``threads`` holds only while training: the caller's thread count comes back, even when training fails,
    and a checkpoint made on one thread resumes on two (the count is not part of the data or the maths)."""

    class CountsThreads(LinearLFP):
        def loss(self, observations, tasks, targets):
            self.threads_seen.append(torch.get_num_threads())
            return super().loss(observations, tasks, targets)

    before = torch.get_num_threads()
    ds = make_dataset(12)
    model = CountsThreads()
    model.threads_seen = []
    fit(model, ds, TrainConfig(learning_rate=0.05, batch_size=4, max_steps=2, threads=2), progress=False)
    assert model.threads_seen == [2, 2]
    assert torch.get_num_threads() == before
    failing = LinearLFP(fail_at_call=1)
    with pytest.raises(KeyboardInterrupt):
        fit(
            failing, ds, TrainConfig(learning_rate=0.05, batch_size=4, max_steps=2, threads=2), progress=False
        )
    assert torch.get_num_threads() == before

    one = TrainConfig(learning_rate=0.05, batch_size=3, max_steps=4, checkpoint_every=2)
    fit(LinearLFP(), ds, dataclasses.replace(one, max_steps=2), checkpoint_dir=tmp_path, progress=False)
    summary = fit(
        LinearLFP(), ds, dataclasses.replace(one, threads=2), checkpoint_dir=tmp_path, progress=False
    )
    assert summary.resumed_from == 2
    with pytest.raises(ConfigError, match="threads must be >= 1"):
        TrainConfig(threads=0)


def test_a_cosine_schedule_decays_to_zero_and_resumes_only_at_the_same_length(tmp_path):
    """``schedule="cosine"`` decays the learning rate from its peak (after warm-up) towards 0 at the last
    step; a run killed mid-way resumes to the same weights, and a checkpoint is refused when the total
    number of steps changes, because the rate at every step depends on it. Constant is unchanged."""
    cfg = TrainConfig(learning_rate=0.1, batch_size=3, epochs=2, checkpoint_every=2, schedule="cosine")
    rates = [learning_rate(cfg, k, 8) for k in range(8)]
    assert rates[0] == pytest.approx(0.1)
    assert all(a > b for a, b in itertools.pairwise(rates))
    assert rates[4] == pytest.approx(0.05)
    assert 0 < rates[-1] < 0.004
    warm = dataclasses.replace(cfg, warmup_steps=2)
    assert [learning_rate(warm, k, 10) for k in (0, 1, 2)] == pytest.approx([0.05, 0.1, 0.1])
    assert {learning_rate(TrainConfig(learning_rate=0.1), k, 8) for k in range(8)} == {0.1}
    # a constant run's resume key is what it was before the field existed, so its checkpoints still resume
    assert "schedule" not in _resume_key(make_dataset(12), TrainConfig())["config"]

    ds = make_dataset(12)
    constant = LinearLFP()
    fit(constant, ds, dataclasses.replace(cfg, schedule="constant"), progress=False)
    ref = LinearLFP()
    fit(ref, ds, cfg, progress=False)
    assert not torch.equal(ref.net.weight, constant.net.weight)
    with pytest.raises(KeyboardInterrupt):
        fit(LinearLFP(fail_at_call=6), ds, cfg, checkpoint_dir=tmp_path, progress=False)
    resumed = LinearLFP()
    assert fit(resumed, ds, cfg, checkpoint_dir=tmp_path, progress=False).resumed_from == 4
    for k, v in ref.net.state_dict().items():
        torch.testing.assert_close(resumed.net.state_dict()[k], v, rtol=0, atol=0)
    with pytest.raises(VlasteerError, match="fresh output directory"):
        fit(LinearLFP(), ds, dataclasses.replace(cfg, max_steps=6), checkpoint_dir=tmp_path, progress=False)
    with pytest.raises(ConfigError, match="schedule must be"):
        TrainConfig(schedule="linear")


def test_a_weight_average_ends_training_at_the_moving_average_and_resumes_to_it(tmp_path):
    """``weight_average=d`` leaves the model at the exponential moving average of its weights after each
    step (decay min(d, (1 + t) / (10 + t)) at update t), computed here by hand from runs of 0..n steps;
    a run killed mid-way resumes to the same average, and off, the resume key is what it was before."""
    ds = make_dataset(12)
    cfg = TrainConfig(learning_rate=0.2, batch_size=3, epochs=2, checkpoint_every=2)
    n = cfg.total_steps(len(ds))
    trajectory = []
    for k in range(n + 1):  # a constant rate's first k steps do not depend on the total
        model = LinearLFP()
        if k:
            fit(model, ds, dataclasses.replace(cfg, max_steps=k), progress=False)
        trajectory.append({name: t.detach().clone() for name, t in model.net.named_parameters()})
    decay = 0.5
    expected = dict(trajectory[0])
    for t in range(1, n + 1):
        d = min(decay, (1 + t) / (10 + t))
        expected = {name: d * expected[name] + (1 - d) * trajectory[t][name] for name in expected}
    averaged = dataclasses.replace(cfg, weight_average=decay)
    ref = LinearLFP()
    fit(ref, ds, averaged, progress=False)
    for name, tensor in ref.net.named_parameters():
        torch.testing.assert_close(tensor.detach(), expected[name], rtol=1e-6, atol=1e-7)
        assert not torch.allclose(tensor.detach(), trajectory[n][name])  # not the last step's weights

    with pytest.raises(KeyboardInterrupt):
        fit(LinearLFP(fail_at_call=4), ds, averaged, checkpoint_dir=tmp_path / "a", progress=False)
    resumed = LinearLFP()
    assert fit(resumed, ds, averaged, checkpoint_dir=tmp_path / "a", progress=False).resumed_from == 2
    for k, v in ref.net.state_dict().items():
        torch.testing.assert_close(resumed.net.state_dict()[k], v, rtol=0, atol=0)
    again = LinearLFP()  # a finished run, started again, ends at the same average, not its raw weights
    assert fit(again, ds, averaged, checkpoint_dir=tmp_path / "a", progress=False).resumed_from == n
    for k, v in ref.net.state_dict().items():
        torch.testing.assert_close(again.net.state_dict()[k], v, rtol=0, atol=0)

    assert "weight_average" not in _resume_key(ds, cfg)["config"]
    fit(LinearLFP(), ds, dataclasses.replace(cfg, max_steps=2), checkpoint_dir=tmp_path / "b", progress=False)
    with pytest.raises(VlasteerError, match="fresh output directory"):
        fit(LinearLFP(), ds, averaged, checkpoint_dir=tmp_path / "b", progress=False)
    with pytest.raises(ConfigError, match="weight_average must be in"):
        TrainConfig(weight_average=1.0)
    with pytest.raises(ConfigError, match="weight_average must be in"):
        TrainConfig(weight_average=-0.1)


def test_fit_refuses_to_resume_on_other_data(tmp_path):
    cfg = TrainConfig(learning_rate=0.05, batch_size=4, max_steps=1)
    fit(LinearLFP(), make_dataset(12, seed=0), cfg, checkpoint_dir=tmp_path, progress=False)
    other = make_dataset(12, seed=0).subset(np.arange(11))
    with pytest.raises(VlasteerError, match="fresh output directory"):
        fit(LinearLFP(), other, cfg, checkpoint_dir=tmp_path, progress=False)


def test_load_explains_what_is_wrong(tmp_path):
    with pytest.raises(VlasteerError, match="not a saved language feedback policy"):
        load(tmp_path)
    (tmp_path / "lfp.json").write_text('{"backend": "qwen3-vl"}')
    with pytest.raises(UnknownNameError, match="qwen3vl"):
        load(tmp_path)
