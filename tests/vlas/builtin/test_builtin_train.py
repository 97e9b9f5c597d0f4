"""Training the built-in VLA: a debug run writes a checkpoint that loads and acts; runs are reproducible."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from vlasteer.errors import ConfigError
from vlasteer.errors import VlasteerError
from vlasteer.vlas.builtin import load_builtin_vla
from vlasteer.vlas.builtin.policy import save_checkpoint
from vlasteer.vlas.builtin.train import train
from vlasteer.vlas.builtin.train_config import PRESETS
from vlasteer.vlas.builtin.train_config import VLATrainConfig

torch.set_num_threads(1)

DEBUG = dataclasses.replace(PRESETS["debug"], channels=(8, 8, 16, 16), width=32)


def tiny_demos(n: int = 32, state_dim: int = 5) -> dict:
    rng = np.random.default_rng(0)
    return {
        "agent_image": rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8),
        "state": rng.normal(size=(n, state_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 10, 3)).astype(np.float32),
        "prompt": ["pick up the green cube" if i % 2 else "close the drawer" for i in range(n)],
        "episode": np.arange(n) // 4,
    }


def test_debug_train_writes_a_loadable_checkpoint(tmp_path) -> None:
    net, summary = train(DEBUG, tiny_demos())
    assert summary["steps"] == 2
    assert np.isfinite(summary["final_train_loss"])
    path = save_checkpoint(net, tmp_path / "vla.pt", summary=summary)
    vla = load_builtin_vla(path)
    assert (vla.metadata.action_horizon, vla.metadata.action_dim, vla.metadata.replan_steps) == (10, 3, 5)
    assert vla.cfg.state_dim == 5  # read from the data, stored in the checkpoint
    obs = {k: tiny_demos()[k][:2] for k in ("agent_image", "wrist_image", "state")}
    chunks = vla.infer(obs, ["pick up the green cube"] * 2, noise_seeds=np.array([1, 2]))
    assert chunks.shape == (2, 10, 3)
    assert np.isfinite(chunks).all()


def test_training_is_deterministic_from_its_seed() -> None:
    a, _ = train(DEBUG, tiny_demos())
    b, _ = train(DEBUG, tiny_demos())
    c, _ = train(dataclasses.replace(DEBUG, seed=1), tiny_demos())
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_bad_configs_and_data_are_rejected() -> None:
    with pytest.raises(ConfigError, match="steps"):
        VLATrainConfig(steps=0)
    with pytest.raises(ConfigError, match="no demonstrations"):
        VLATrainConfig(task_episodes=0, subtask_episodes=0)
    demos = tiny_demos()
    demos["agent_image"] = demos["agent_image"][:, :32]
    with pytest.raises(VlasteerError, match="agent_image"):
        train(DEBUG, demos)
    with pytest.raises(VlasteerError, match="lack"):
        train(DEBUG, {k: v for k, v in tiny_demos().items() if k != "actions"})


def test_a_file_that_is_not_a_checkpoint_is_refused(tmp_path) -> None:
    bogus = tmp_path / "x.pt"
    torch.save({"weights": 1}, bogus)
    with pytest.raises(VlasteerError, match="not a built-in VLA checkpoint"):
        load_builtin_vla(bogus)


def test_augmentation_is_seeded_bounded_and_changes_images() -> None:
    from vlasteer.vlas.builtin.train import augment_images

    images = torch.from_numpy(tiny_demos(4)["agent_image"])
    a = augment_images(images, torch.Generator().manual_seed(0), spatial=True)
    b = augment_images(images, torch.Generator().manual_seed(0), spatial=True)
    c = augment_images(images, torch.Generator().manual_seed(1), spatial=False)
    assert a.shape == images.shape
    assert torch.equal(a, b)
    assert float(a.min()) >= 0.0
    assert float(a.max()) <= 255.0
    assert (a - images.float()).abs().mean() > 1.0
    assert (a - c).abs().mean() > 1.0
