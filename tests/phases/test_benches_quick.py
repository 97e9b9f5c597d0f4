"""The benches that read a finished run, on the session's quick pipeline run (tests/phases/conftest.py)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _bench(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_training_condition_bench_pairs_sft_with_the_oracle_subtask_schedule(
    quick_run: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """The oracle arm tells the VLA the simulator's subtask at every replan step; SFT − oracle is paired on
    the same seeds, task by task and pooled."""
    import numpy as np

    from vlasteer.phases.rundir import RunDir
    from vlasteer.phases.snapshot import load_snapshot

    root = tmp_path / "run"
    shutil.copytree(quick_run["run"], root)  # the bench adds episodes to the store: not to the shared run
    module = _bench("training_condition")
    out = tmp_path / "tc.json"
    argv = ["training_condition.py", "--run", str(root), "--rollouts", "2", "--methods", "vla,sft,oracle"]
    monkeypatch.setattr(sys, "argv", [*argv, "--json", str(out)])
    assert module.main() == 0
    result = json.loads(out.read_text())
    tasks = list(load_snapshot(root / "config.json").exp.tasks)
    assert [r["task"] for r in result["rows"]] == [*tasks, "pooled"]
    pooled = result["rows"][-1]
    assert pooled["oracle"]["n"] == pooled["sft"]["n"] == 2 * len(tasks)
    diff = pooled["sft_minus_oracle"]
    assert diff["diff"] == pytest.approx(pooled["sft"]["rate"] - pooled["oracle"]["rate"])
    assert diff["verdict"] in ("held", "not resolved", "contradicted")

    import dataclasses

    run = RunDir(dataclasses.replace(load_snapshot(root / "config.json"), run=root))
    eps = run.store.episodes()
    oracle = eps[eps["job"].str.contains("/oracle/")]
    assert len(oracle) == 2 * len(tasks)
    for prompts, subtasks in zip(oracle["prompts"], oracle["subtasks"], strict=True):
        assert len(prompts) > 0
        assert list(prompts) == list(subtasks)  # the simulator's subtask at every replan step
    sft = eps[eps["job"].str.contains("/sft/") & eps["job"].str.startswith("bench/")]
    assert sorted(np.asarray(sft["seed"])) == sorted(np.asarray(oracle["seed"]))

    # the cross-run ablation pairs the same episodes: π^SFT against itself is 0, against the oracle the bench's
    ablation = _bench("rft_levers_ablation")
    out2 = tmp_path / "ablation.json"
    argv = ["rft_levers_ablation.py", "--base", str(root), "--arm", f"same={root}", "--method", "sft"]
    monkeypatch.setattr(sys, "argv", [*argv, "--json", str(out2)])
    assert ablation.main() == 0
    diffs = json.loads(out2.read_text())["diffs"]
    assert diffs["SFT[same] - SFT"]["mean"] == 0.0
    assert diffs["SFT - Oracle"]["mean"] == pytest.approx(diff["diff"])
    assert diffs["SFT - Oracle"]["n"] == 2 * len(tasks)
    assert diffs["Oracle - VLA"]["mean"] == pytest.approx(pooled["oracle"]["rate"] - pooled["vla"]["rate"])

    monkeypatch.setattr(sys, "argv", ["training_condition.py", "--run", str(root), "--methods", "sft,oracel"])
    with pytest.raises(SystemExit):
        module.main()
    assert "unknown --methods oracel" in capsys.readouterr().err


def test_gate_stability_bench_reports_the_run_s_own_gate_and_refuses_a_sealed_run(
    quick_run: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    module = _bench("gate_stability")

    root: Path = quick_run["run"]
    out = tmp_path / "gs.json"
    argv = ["gate_stability.py", "--run", str(root), "--seeds", "2", "--draws", "3", "--ensemble", "2"]
    argv += ["--ensemble-draws", "1", "--json", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    assert module.main() == 0
    result = json.loads(out.read_text())
    threshold = json.loads((root / "threshold.json").read_text())
    assert result["shipped"]["q_hat"] == pytest.approx(float(threshold["q_hat"]))
    assert len(result["single_head"]["outcomes"]) == 2
    assert result["dcal_draw"]["summary"]["n"] == 3
    assert result["ensemble"]["members"] == 2
    assert len(result["ensemble"]["outcomes"]) == 1

    sealed = tmp_path / "sealed"
    sealed.mkdir()
    config = json.loads((root / "config.json").read_text())
    (sealed / "config.json").write_text(json.dumps({**config, "seed_block": "sealed", "run": str(sealed)}))
    monkeypatch.setattr(sys, "argv", ["gate_stability.py", "--run", str(sealed)])
    with pytest.raises(SystemExit):
        module.main()
    assert "sealed run" in capsys.readouterr().err


def test_lfp_seeds_bench_retrains_each_arm_per_seed_pairs_it_with_the_default_and_reuses_finished_copies(
    quick_run: dict, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """bench/lfp_seeds.py forks the run after exp per (arm, seed), trains π^SFT with the arm's flags and the
    seed, benches every copy on the same closed-loop episodes and pairs each arm with the default."""
    from vlasteer.language_policy import load

    module = _bench("lfp_seeds")
    shared = (quick_run["run"] / "stages.json").read_text()
    out = tmp_path / "copies"
    argv = ["--base", str(quick_run["run"]), "--out", str(out), "--seeds", "0", "--episodes", "1"]
    argv += ["--arm", "history=--sft.history --sft.history-dropout 0.5", "--no-progress"]
    result = module.main([*argv, "--json", str(tmp_path / "seeds.json")])
    default, history = out / "default" / "seed0", out / "history" / "seed0"
    assert load(default / "checkpoints" / "sft", device="cpu").config.history is False
    assert load(history / "checkpoints" / "sft", device="cpu").config.history is True
    assert json.loads((history / "config.json").read_text())["run"] == str(history)
    assert set(json.loads((history / "stages.json").read_text())) == {"exp", "narrate", "sft"}
    d = result["arms"]["history"]["minus_default"]
    assert d["pooled"]["n"] == 7  # one episode per training task, one training seed
    assert d["per_seed"]["0"]["mean"] == pytest.approx(d["pooled"]["mean"])
    assert d["over_seeds"] is None  # one training seed: no interval over seeds
    assert -100 <= d["pooled"]["lo"] <= d["pooled"]["mean"] <= d["pooled"]["hi"] <= 100
    assert json.loads((tmp_path / "seeds.json").read_text())["seeds"] == [0]
    # the shared run is untouched, and a rerun trains nothing again
    assert (quick_run["run"] / "stages.json").read_text() == shared
    stamp = (history / "checkpoints" / "sft" / "model.pt").stat().st_mtime_ns
    benched = (history / "narration_bench.json").stat().st_mtime_ns
    assert module.main(argv)["arms"] == result["arms"]  # the same table from the stored benches
    assert (history / "checkpoints" / "sft" / "model.pt").stat().st_mtime_ns == stamp
    assert (history / "narration_bench.json").stat().st_mtime_ns == benched
    assert module.main([*argv, "--episodes", "2"])["arms"]["history"]["minus_default"]["pooled"]["n"] == 14

    with pytest.raises(SystemExit):
        module.main([*argv[:6], "--arm", "default=--sft.history"])
    assert "new name" in capsys.readouterr().err
    sealed = tmp_path / "sealed"
    sealed.mkdir()
    config = json.loads((quick_run["run"] / "config.json").read_text())
    (sealed / "config.json").write_text(json.dumps({**config, "seed_block": "sealed"}))
    with pytest.raises(SystemExit):
        module.main(["--base", str(sealed), "--out", str(out)])
    assert "sealed run" in capsys.readouterr().err
