"""``vlasteer sft --run DIR``: the SFT stage from the run's config, recorded in stages.json, resumable.

A debug-sized run (two steps, a checkpoint after each) trains, a rerun trains nothing, a killed training
continues from its last step checkpoint, and RFT's training starts from the SFT checkpoint.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from vlasteer import cli
from vlasteer.language_dataset import LanguageDataset
from vlasteer.language_policy import load
from vlasteer.lfp_train_config import TrainConfig
from vlasteer.lfps import TRAIN_STATE
from vlasteer.lfps import train_lfp
from vlasteer.lfps.builtin import BuiltinLFP
from vlasteer.lfps.wordpiece import WordPiece
from vlasteer.lfps.wordpiece import minilm_tokenizer_file

DEBUG = ["--sft.train.max-steps", "2", "--sft.train.checkpoint-every", "1", "--sft.onpolicy-rounds", "0"]
"""Two optimiser steps with a checkpoint after each, no on-policy rounds: the train-and-resume smoke size."""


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


def test_the_stage_trains_from_the_runs_config_records_itself_and_a_rerun_trains_nothing(
    tmp_path, data_file, capsys
):
    run = tmp_path / "run"
    args = ["sft", "--preset", "quick", "--run", str(run), "--no-progress", *DEBUG]
    assert cli.main(args) == 0
    out = run / "checkpoints" / "sft"
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["steps"] == 2
    assert len(summary["losses"]) == 2
    assert summary["resumed_from"] == 0
    assert sorted(p.name for p in (out / TRAIN_STATE).glob("step_*")) == ["step_0000001", "step_0000002"]
    assert isinstance(load(out), BuiltinLFP)
    assert (run / "checkpoints" / "base" / "lfp.json").is_file()  # π^Base, saved by the stage
    # both score the tokens of D_nar's targets: π^SFT was trained on them, π^Base is given them
    tok = WordPiece(minilm_tokenizer_file())
    said = {
        i
        for row in tok.encode(["put the bowl on the microwave", "close the microwave door"], 32)
        for i in row
    }
    for name in ("base", "sft"):
        assert set(load(run / "checkpoints" / name).config.output_ids) == said | {tok.eos_id}
    stage = json.loads((run / "stages.json").read_text())["sft"]
    assert stage["steps"] == 2
    assert [r["round"] for r in stage["rounds"]] == [0]
    snapshot = json.loads((run / "config.json").read_text())
    assert snapshot["sft"]["train"]["max_steps"] == 2  # the run's config now says how π^SFT was trained

    # the bare command reads the snapshot: same sizes, nothing retrained
    stamp = (out / "model.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert cli.main(["sft", "--run", str(run), "--no-progress"]) == 0
    assert "2 steps" in capsys.readouterr().out
    assert (out / "model.pt").stat().st_mtime_ns == stamp
    assert json.loads((out / "train_summary.json").read_text())["losses"] == summary["losses"]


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


def test_the_qwen_backend_trains_through_the_same_stage(tmp_path, data_file):
    pytest.importorskip("peft")
    from vlasteer.testing.tiny_qwen import make_tiny_qwen3vl

    base = make_tiny_qwen3vl(tmp_path / "tiny-qwen3vl")
    run = tmp_path / "run"
    args = ["sft", "--preset", "quick", "--run", str(run), "--device", "cpu", "--no-progress", *DEBUG]
    args += ["--sft.backend", "qwen3vl", "--sft.model", str(base), "--sft.train.batch-size", "1"]
    assert cli.main(args) == 0
    out = run / "checkpoints" / "sft"
    assert type(load(out)).__name__ == "Qwen3VLLFP"
    assert (out / "adapter" / "adapter_model.safetensors").is_file()
    assert json.loads((out / "train_summary.json").read_text())["steps"] == 2
    assert json.loads((run / "stages.json").read_text())["sft"]["steps"] == 2
