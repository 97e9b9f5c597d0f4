"""On-policy narration rounds in stage 3 (``vlasteer sft``): π^SFT's own rollouts are narrated and learnt, resumably."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from vlasteer.envs.tabletop import get_task
from vlasteer.errors import ConfigError
from vlasteer.language_policy import LanguageDataset
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.schema import SFTConfig


def _tiny(run: Path, rounds: int):
    quick = PRESETS["quick"]
    tiny_train = dataclasses.replace(quick.sft.train, max_steps=2, checkpoint_every=1)
    return dataclasses.replace(
        quick,
        run=run,
        progress=False,
        batch_size=4,
        exp=dataclasses.replace(quick.exp, tasks=("cube_sort",), rollouts=2),
        sft=dataclasses.replace(
            quick.sft,
            train=tiny_train,
            onpolicy_rounds=rounds,
            onpolicy_rollouts=2,
            onpolicy_train=tiny_train,
        ),
    )


def test_rounds_narrate_the_lfps_own_rollouts_and_a_rerun_redoes_nothing(tmp_path: Path) -> None:
    from vlasteer import cli
    from vlasteer.phases.narrate import collect_exp
    from vlasteer.phases.narrate import narrate
    from vlasteer.phases.rundir import lfp_digest
    from vlasteer.phases.rundir import open_run
    from vlasteer.phases.sft import run_sft

    run = open_run(_tiny(tmp_path / "run", rounds=2))
    collect_exp(run)
    narrate(run)
    # `vlasteer sft --run DIR` is the stage itself: the snapshot's rounds run, and stages.json records them
    assert cli.main(["sft", "--run", str(run.root)]) == 0
    first = run.stages()["sft"]

    assert [r["round"] for r in first["rounds"]] == [0, 1, 2]
    for name in ("sft_round0", "sft_round1", "sft"):
        assert (run.checkpoint(name) / "train_summary.json").is_file(), name
    assert not run.checkpoint("sft_round2").exists()  # the last round is checkpoints/sft

    d_nar = LanguageDataset.load(run.dataset("nar"))
    r1 = LanguageDataset.load(run.dataset("nar_round1"))
    r2 = LanguageDataset.load(run.dataset("nar_round2"))
    assert len(d_nar) < len(r1) < len(r2)
    assert r1.target[: len(d_nar)] == d_nar.target  # every round keeps D_nar and the earlier rounds
    assert r2.target[: len(r1)] == r1.target
    new = r1.episode[len(d_nar) :]
    assert new.min() >= 1_000_000
    assert np.all(d_nar.episode < 1_000_000)
    subtasks = set(get_task("cube_sort").subtasks)
    assert (
        set(r1.target[len(d_nar) :]) <= subtasks
    )  # the oracle narrator labels with the simulator's subtasks

    # round r's rollouts are driven by round r-1's LFP, and named after it
    jobs = set(run.store.episodes()["job"])
    assert f"sft/onpolicy/round1/cube_sort/viewpoint/{lfp_digest(run.checkpoint('sft_round0'))}" in jobs
    assert f"sft/onpolicy/round2/cube_sort/viewpoint/{lfp_digest(run.checkpoint('sft_round1'))}" in jobs
    info = json.loads(run.path("datasets", "narration_round1.json").read_text())
    assert info["episodes"] == 2
    assert 0.0 <= info["label_accuracy"]["cube_sort"] <= 1.0

    # a rerun trains nothing and rolls nothing out again
    stamps = {
        n: (run.checkpoint(n) / "model.pt").stat().st_mtime_ns for n in ("sft_round0", "sft_round1", "sft")
    }
    episodes = len(run.store.episodes())
    again = run_sft(run)
    assert again["rounds"] == first["rounds"]
    assert stamps == {n: (run.checkpoint(n) / "model.pt").stat().st_mtime_ns for n in stamps}
    assert len(run.store.episodes()) == episodes


def test_zero_rounds_is_the_papers_single_pass(tmp_path: Path) -> None:
    from vlasteer.phases.narrate import collect_exp
    from vlasteer.phases.narrate import narrate
    from vlasteer.phases.rundir import open_run
    from vlasteer.phases.sft import run_sft

    run = open_run(_tiny(tmp_path / "run", rounds=0))
    collect_exp(run)
    narrate(run)
    out = run_sft(run)
    assert [r["round"] for r in out["rounds"]] == [0]
    assert (run.checkpoint("sft") / "train_summary.json").is_file()
    assert not run.checkpoint("sft_round0").exists()
    assert not run.dataset("nar_round1").exists()


def test_a_negative_round_count_is_refused() -> None:
    with pytest.raises(ConfigError, match="onpolicy_rounds"):
        SFTConfig(onpolicy_rounds=-1)
    with pytest.raises(ConfigError, match="onpolicy_rollouts"):
        SFTConfig(onpolicy_rollouts=0)
