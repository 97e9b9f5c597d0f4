"""The built-in LFP's first view (``initial_view``, ``sft.initial_view``): the agent view at the episode's
first replan step as 16 more prompt tokens, or (``initial_fusion="channels"``) as three more input channels of
the agent encoder's first convolution. It is read, taught, validated and saved; datasets, closed-loop
rollouts and the asynchronous LFP hand it over; an LFP that does not read it is unchanged.

The cue datasets have one noise image as every row's current view; only the first view says the subtask.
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
from vlasteer.lfp_io import INITIAL_IMAGE
from vlasteer.lfp_training import TrainConfig
from vlasteer.lfps import new_policy
from vlasteer.lfps import train_lfp
from vlasteer.lfps.builtin import BuiltinLFP

TRAIN = TrainConfig(learning_rate=3e-3, batch_size=8, epochs=100)


def initial_cued(n: int = 16, size: int = 32) -> LanguageDataset:
    """Every row's current views are one noise image; rows of even index started from first view A, odd from B,
    and A's episodes are picking while B's are carrying."""
    rng = np.random.default_rng(0)
    phase = np.arange(n) % 2
    agent = np.repeat(rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8), n, axis=0)
    wrist = np.repeat(rng.integers(0, 256, (1, size, size, 3), dtype=np.uint8), n, axis=0)
    firsts = rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)
    return LanguageDataset(agent, wrist, [TASK] * n, [TARGETS[p] for p in phase], initial_image=firsts[phase])


@pytest.mark.slow
@pytest.mark.parametrize("fusion", ["tokens", "channels"])
def test_the_first_view_teaches_what_the_current_images_cannot(fusion):
    ds = initial_cued()
    obs, tasks = ds.observations(range(4)), list(ds.task[:4])
    assert obs[INITIAL_IMAGE].shape == (4, 32, 32, 3)
    with_first = BuiltinLFP(dataclasses.replace(SMALL, initial_view=True, initial_fusion=fusion))
    with_first.train(ds, TRAIN, progress=False)
    assert with_first.generate(obs, tasks) == [ds.target[i] for i in range(4)]
    current_only = BuiltinLFP(SMALL)
    current_only.train(ds, TRAIN, progress=False)
    assert len(set(current_only.generate(obs, tasks))) == 1  # identical inputs, one line


def test_a_missing_first_view_is_the_first_step_and_a_malformed_one_is_refused(tmp_path):
    ds = initial_cued(4)
    obs = ds.observations(range(4))
    lfp = BuiltinLFP(dataclasses.replace(SMALL, initial_view=True))
    features = lfp.features(obs, [TASK] * 4)
    assert not np.allclose(features[0], features[1])  # same current views, different first views
    # without the key the current view is the first one (an episode's o_0, as the gate sees it)
    no_key = {k: v for k, v in obs.items() if k != INITIAL_IMAGE}
    np.testing.assert_allclose(
        lfp.features(no_key, [TASK] * 4),
        lfp.features(dict(no_key, **{INITIAL_IMAGE: obs["agent_image"]}), [TASK] * 4),
        atol=1e-6,
    )
    with pytest.raises(VlasteerError, match=r"initial_agent_image.*like agent_image"):
        lfp.generate(dict(obs, **{INITIAL_IMAGE: obs[INITIAL_IMAGE][:2]}), [TASK] * 4)
    with pytest.raises(VlasteerError, match=r"initial_agent_image.*like agent_image"):
        lfp.generate(dict(obs, **{INITIAL_IMAGE: obs[INITIAL_IMAGE].astype(np.float32)}), [TASK] * 4)
    assert load(lfp.save(tmp_path / "lfp"), device="cpu").config.initial_view is True
    manifest = json.loads((tmp_path / "lfp" / "lfp.json").read_text())
    manifest["config"].pop("initial_view")  # written before the setting existed
    (tmp_path / "lfp" / "lfp.json").write_text(json.dumps(manifest))
    with pytest.raises(RuntimeError):  # its weights hold the first-view segment the config no longer has
        load(tmp_path / "lfp", device="cpu")
    assert load(BuiltinLFP(SMALL).save(tmp_path / "old"), device="cpu").config.initial_view is False
    with pytest.raises(ConfigError, match="reads images and the task only"):
        new_policy("qwen3vl", initial_view=True)


def test_a_dataset_keeps_its_first_views_through_save_subset_and_concat(tmp_path):
    ds = initial_cued(6)
    back = LanguageDataset.load(ds.save(tmp_path / "D.npz"))
    np.testing.assert_array_equal(back.initial_image, ds.initial_image)
    assert back.fingerprint() == ds.fingerprint()
    np.testing.assert_array_equal(ds.subset([3, 0]).initial_image, ds.initial_image[[3, 0]])
    assert LanguageDataset.concat([ds, ds]).initial_image.shape == (12, 32, 32, 3)
    plain = dataclasses.replace(ds, initial_image=None)
    assert LanguageDataset.concat([ds, plain]).initial_image is None
    assert INITIAL_IMAGE not in plain.observations([0])
    assert plain.fingerprint() != ds.fingerprint()
    rows = [
        {
            "agent_image": ds.agent_image[i],
            "wrist_image": ds.wrist_image[i],
            "initial_image": ds.initial_image[i],
            "task": TASK,
            "target": ds.target[i],
        }
        for i in range(3)
    ]
    np.testing.assert_array_equal(LanguageDataset.from_rows(rows).initial_image, ds.initial_image[:3])
    with pytest.raises(VlasteerError, match="initial_image must be"):
        dataclasses.replace(ds, initial_image=ds.initial_image[:5])


def test_an_lfp_that_does_not_read_it_trains_the_same_on_a_dataset_that_records_it(tmp_path):
    """D_nar records first views for every run; the default LFP's training must not change."""
    ds = initial_cued(8)
    train = TrainConfig(max_steps=3, batch_size=4)
    for name, data in (("with", ds), ("without", dataclasses.replace(ds, initial_image=None))):
        train_lfp(data, tmp_path / name, train, progress=False)
    a = load(tmp_path / "with", device="cpu").net.state_dict()
    b = load(tmp_path / "without", device="cpu").net.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert bool((a[key] == b[key]).all()), key
    # and with it, the other weights start where they start without it
    first = BuiltinLFP(dataclasses.replace(SMALL, initial_view=True)).net.state_dict()
    plain = BuiltinLFP(SMALL).net.state_dict()
    assert set(first) - set(plain) == {"initial_segment"}
    for key in plain:
        assert bool((first[key] == plain[key]).all()), key


class _Recorder:
    """A policy that records what it is handed and says one line."""

    def __init__(self) -> None:
        self.seen: list[dict] = []

    def generate(self, observations, tasks):
        self.seen.append({k: np.array(v) for k, v in observations.items()})
        return ["go"] * len(tasks)


def _seen(policy: _Recorder, value: int) -> None:
    """Wait (bounded) until the policy was handed the frame of ``value``: the async worker runs on its own."""
    import time

    deadline = time.monotonic() + 10
    while not any(int(s["agent_image"][0, 0, 0, 0]) == value for s in policy.seen):
        assert time.monotonic() < deadline, f"the LFP never saw frame {value}"
        time.sleep(0.005)


def _frame(value: int) -> dict[str, np.ndarray]:
    img = np.full((2, 8, 8, 3), value, np.uint8)
    img[1] += 1
    return {"agent_image": img, "wrist_image": img}


@pytest.mark.parametrize("source", ["closed_loop", "async"])
def test_rollouts_hand_the_lfp_each_episodes_first_agent_view(source):
    from vlasteer.deploy.steering.async_lfp import AsyncLFP
    from vlasteer.environment import EnvInfo
    from vlasteer.environment import EpisodeSpec
    from vlasteer.rollouts.language_sources import ClosedLoopLFP

    policy = _Recorder()
    lfp = ClosedLoopLFP(policy) if source == "closed_loop" else AsyncLFP(policy, first="wait")
    spec = EpisodeSpec(task="cube_sort", seed=0)
    info = EnvInfo(spec=spec, instruction="sort the cubes", max_steps=100)
    try:
        for i in (0, 1):
            lfp.reset(i, spec, info)
        for step, value in enumerate((10, 20, 30)):
            lfp.prompts(None, [0, 1], _frame(value), np.array([step, step]))
            _seen(policy, value)
        lfp.reset(1, spec, info)  # env 1 starts a new episode: its first view is the next one it sees
        lfp.prompts(None, [0, 1], _frame(40), np.array([3, 0]))
        _seen(policy, 40)
    finally:
        if source == "async":
            lfp.close()
    rows = [
        (int(s["agent_image"][r, 0, 0, 0]), int(s[INITIAL_IMAGE][r, 0, 0, 0]))
        for s in policy.seen
        for r in range(len(s["agent_image"]))
    ]
    # (current, first) per row; env 1's rows are +1
    assert rows == [(10, 10), (11, 11), (20, 10), (21, 11), (30, 10), (31, 11), (40, 10), (41, 41)]


CHANNELS = dataclasses.replace(SMALL, initial_view=True, initial_fusion="channels")


def test_fused_channels_start_as_the_lfp_without_a_first_view_and_add_no_prompt_tokens(tmp_path):
    """Zero-initialised channels: an untrained LFP computes what it would without the first view, so every
    other task's training starts where it did; the prompt keeps its length; the form is saved."""
    ds = initial_cued(4)
    obs, tasks = ds.observations(range(4)), [TASK] * 4
    fused, plain = BuiltinLFP(CHANNELS), BuiltinLFP(SMALL)
    current_only = {k: v for k, v in obs.items() if k != INITIAL_IMAGE}
    np.testing.assert_allclose(fused.features(obs, tasks), plain.features(current_only, tasks), atol=1e-6)
    a, b = fused.net.state_dict(), plain.net.state_dict()
    assert set(a) - set(b) == {"agent.fuse.weight"}
    assert not a["agent.fuse.weight"].any()
    for key in b:
        assert bool((a[key] == b[key]).all()), key
    import torch

    def prompt_length(lfp, observations):
        side = lfp._side(observations, 4)
        return lfp._shared_memory(
            observations["agent_image"], observations["wrist_image"], tasks, side
        ).memory.shape[1]

    assert prompt_length(fused, obs) == prompt_length(plain, current_only)
    # once trained the first view matters, and through the agent encoder only
    fused.train(ds, TrainConfig(max_steps=3, batch_size=4), progress=False)
    assert fused.net.agent.fuse.weight.abs().sum() > 0
    assert not hasattr(fused.net.wrist, "fuse")
    swapped = dict(obs, **{INITIAL_IMAGE: obs[INITIAL_IMAGE][::-1].copy()})
    assert not np.allclose(fused.features(obs, tasks), fused.features(swapped, tasks))
    back = load(fused.save(tmp_path / "lfp"), device="cpu")
    assert back.config.initial_fusion == "channels"
    np.testing.assert_allclose(back.features(obs, tasks), fused.features(obs, tasks), atol=1e-6)
    with torch.no_grad(), pytest.raises(ValueError, match="does not read one, or missing"):
        fused.net.encode(
            *(torch.zeros(1, 32, 32, 3, dtype=torch.uint8),) * 2,
            torch.zeros(1, 2, dtype=torch.long),
            torch.zeros(1, 2, dtype=torch.bool),
        )


def test_random_shifts_move_the_current_and_the_first_view_together():
    """With augmentation the two views of a row are shifted by one offset, so "has the mug left its start
    spot" stays a comparison of the same pixels."""
    import torch

    from vlasteer.lfps.builtin_net import ViewEncoder

    enc = ViewEncoder(16, 32, augment_shift=4).train()
    enc.fuse = torch.nn.Conv2d(3, 32, 5, stride=2, padding=2, bias=False)
    seen = []
    enc.net[0].register_forward_hook(lambda m, i, o: seen.append(i[0]))
    enc.fuse.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    img = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8))
    torch.manual_seed(0)
    enc(img, img.clone())
    current, first = seen
    assert torch.equal(current, first)  # one image as both views: identical after the shift
    torch.manual_seed(0)
    enc(img, img.clone())
    assert torch.equal(seen[2], current)  # the shift draws from torch's seeded generator


def test_the_fusion_needs_the_first_view_and_one_of_its_two_names():
    with pytest.raises(ConfigError, match="initial_view is off"):
        dataclasses.replace(SMALL, initial_fusion="channels")
    with pytest.raises(ConfigError, match="'tokens' or 'channels'"):
        dataclasses.replace(SMALL, initial_view=True, initial_fusion="pixels")
    from vlasteer.phases.schema import SFTConfig

    with pytest.raises(ConfigError, match=r"set sft\.initial_view too"):
        SFTConfig(initial_fusion="channels")
    assert SFTConfig(initial_view=True, initial_fusion="channels").initial_fusion == "channels"
