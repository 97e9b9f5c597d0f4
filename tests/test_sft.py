"""``vlasteer sft``: the debug preset trains two steps, survives a kill, resumes, and leaves finished work alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
from vlasteer.sft import TRAIN_STATE
from vlasteer.sft import train_lfp

from vlasteer import cli
from vlasteer.language_policy import LanguageDataset
from vlasteer.language_policy import TrainConfig
from vlasteer.language_policy import load
from vlasteer.lfps.builtin import BuiltinLFP


@pytest.fixture
def data_file(tmp_path):
    rng = np.random.default_rng(0)
    n = 6
    ds = LanguageDataset(
        agent_image=rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
        wrist_image=rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
        task=["close the microwave door"] * n,
        target=["put the bowl on the microwave", "close the microwave door"] * (n // 2),
    )
    return ds.save(tmp_path / "run" / "datasets" / "D_nar.npz")


def test_debug_preset_trains_two_steps_and_a_rerun_resumes_not_retrains(tmp_path, data_file, capsys):
    run = tmp_path / "run"
    args = [
        "sft",
        "--preset",
        "debug",
        "--run",
        str(run),
        "--device",
        "cpu",
        "--no-progress",
        "--json",
        str(tmp_path / "s.json"),
    ]
    assert cli.main(args) == 0
    out = run / "checkpoints" / "lfp_sft"
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["steps"] == 2
    assert len(summary["losses"]) == 2
    assert summary["resumed_from"] == 0
    assert sorted(p.name for p in (out / TRAIN_STATE).glob("step_*")) == ["step_0000001", "step_0000002"]
    lfp = load(out)
    assert isinstance(lfp, BuiltinLFP)

    capsys.readouterr()
    assert cli.main(args) == 0
    assert "already trained" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["losses"] == summary["losses"]


@pytest.mark.slow
def test_killed_run_continues_from_its_last_checkpoint_step(tmp_path, data_file, monkeypatch):
    ds = LanguageDataset.load(data_file)
    cfg = TrainConfig(learning_rate=1e-3, batch_size=2, max_steps=3, checkpoint_every=1)
    ref = train_lfp(ds, tmp_path / "ref", cfg, device="cpu", progress=False)

    calls = {"n": 0}
    real_loss = BuiltinLFP.loss

    def dying_loss(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # killed during step 3
        return real_loss(self, *a, **k)

    monkeypatch.setattr(BuiltinLFP, "loss", dying_loss)
    with pytest.raises(KeyboardInterrupt):
        train_lfp(ds, tmp_path / "out", cfg, device="cpu", progress=False)
    monkeypatch.setattr(BuiltinLFP, "loss", real_loss)
    resumed = train_lfp(ds, tmp_path / "out", cfg, device="cpu", progress=False)
    assert resumed.resumed_from == 2
    assert resumed.steps == 3
    assert resumed.losses == pytest.approx(ref.losses, abs=1e-6)
    obs, tasks = ds.observations(range(4)), list(ds.task[:4])
    np.testing.assert_array_equal(
        load(tmp_path / "out").features(obs, tasks), load(tmp_path / "ref").features(obs, tasks)
    )


def test_missing_inputs_get_clear_errors(tmp_path, capsys):
    assert cli.main(["sft", "--no-progress"]) == 2
    assert "--run DIR" in capsys.readouterr().err
    assert cli.main(["sft", "--run", str(tmp_path), "--no-progress"]) == 2
    assert "vlasteer narrate" in capsys.readouterr().err


@pytest.mark.slow
def test_rft_path_starts_from_the_sft_checkpoint(tmp_path, data_file):
    ds = LanguageDataset.load(data_file)
    sft = train_lfp(
        ds,
        tmp_path / "sft",
        TrainConfig(learning_rate=1e-3, batch_size=2, max_steps=2),
        device="cpu",
        progress=False,
    )
    assert sft.steps == 2
    # a vanishing learning rate: what comes out is what went in, so the start was the SFT weights
    rft_cfg = TrainConfig(learning_rate=1e-12, weight_decay=0.0, batch_size=2, max_steps=1)
    train_lfp(
        ds.subset([0, 1]), tmp_path / "rft", rft_cfg, init=tmp_path / "sft", device="cpu", progress=False
    )
    obs, tasks = ds.observations(range(3)), list(ds.task[:3])
    np.testing.assert_allclose(
        load(tmp_path / "rft").features(obs, tasks), load(tmp_path / "sft").features(obs, tasks), atol=1e-5
    )
    fresh = BuiltinLFP(load(tmp_path / "sft").config)
    assert not np.allclose(fresh.features(obs, tasks), load(tmp_path / "sft").features(obs, tasks), atol=1e-3)


def test_debug_preset_with_the_qwen_backend(tmp_path, data_file):
    pytest.importorskip("peft")
    from vlasteer.testing.tiny_qwen import make_tiny_qwen3vl

    base = make_tiny_qwen3vl(tmp_path / "tiny-qwen3vl")
    out = tmp_path / "qwen_sft"
    args = [
        "sft",
        "--preset",
        "debug",
        "--backend",
        "qwen3vl",
        "--model",
        str(base),
        "--data",
        str(data_file),
        "--out",
        str(out),
        "--device",
        "cpu",
        "--no-progress",
    ]
    assert cli.main(args) == 0
    lfp = load(out)
    assert type(lfp).__name__ == "Qwen3VLLFP"
    assert (out / "adapter" / "adapter_model.safetensors").is_file()
    assert json.loads((out / "train_summary.json").read_text())["steps"] == 2
