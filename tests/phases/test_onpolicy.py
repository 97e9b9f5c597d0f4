"""On-policy narration rounds in stage 3 (``vlasteer sft``): π^SFT's own rollouts are narrated and learnt, resumably."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from vlasteer.envs.tabletop import get_task
from vlasteer.errors import ConfigError
from vlasteer.language_dataset import LanguageDataset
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
    assert 0 <= info["corrections_repeated"] <= len(r1) - len(d_nar)  # counted; the default 1 repeats none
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


def test_with_proprio_and_history_every_row_records_what_the_lfp_reads_and_its_own_rollouts_use_it(
    tmp_path: Path,
) -> None:
    """``sft.proprio`` and ``sft.history``: D_nar and each round's rows carry the simulator's state at their
    replan step and the line of the step before (the narrator's in D_exp, π^SFT's own in a round); π^Base and
    every π^SFT read both, and the rounds' closed-loop rollouts (which need them) run."""
    from vlasteer.language_policy import load
    from vlasteer.phases.narrate import collect_exp
    from vlasteer.phases.narrate import narrate
    from vlasteer.phases.rundir import open_run
    from vlasteer.phases.sft import run_sft

    cfg = _tiny(tmp_path / "run", rounds=1)
    run = open_run(dataclasses.replace(cfg, sft=dataclasses.replace(cfg.sft, proprio=True, history=True)))
    collect_exp(run)
    narrate(run)
    d_nar = LanguageDataset.load(run.dataset("nar"))
    assert d_nar.state is not None
    assert d_nar.state.shape == (len(d_nar), 6)
    # row k is replan step `step` of its episode: its state is the stored step's, h = replan_steps apart
    key = run.store.episodes("exp/cube_sort/viewpoint").sort_values("index").iloc[0]
    steps = run.store.load_steps(key["key"])
    first = d_nar.episode == d_nar.episode.min()
    h = int(key["replan_steps"])
    np.testing.assert_array_equal(d_nar.state[first], steps["state"][::h][d_nar.step[first]])
    labels = list(key["subtasks"])  # the oracle narrator's labels are the simulator's subtasks
    assert [d_nar.previous[i] for i in np.flatnonzero(first)] == [
        labels[t - 1] if t else "" for t in d_nar.step[first]
    ]
    run_sft(run)
    for name in ("base", "sft_round0", "sft"):
        lfp = load(run.checkpoint(name), device="cpu")
        assert (lfp.config.state_dim, lfp.config.history) == (6, True), name
    r1 = LanguageDataset.load(run.dataset("nar_round1"))
    assert r1.state is not None
    assert len(r1) > len(d_nar)
    # a round row's previous line is what π^SFT_0 said at the step before, as it reads it in closed loop
    episode = run.store.episodes(next(j for j in set(run.store.episodes()["job"]) if "round1" in j)).iloc[0]
    said = list(episode["prompts"])
    rows = [i for i in range(len(d_nar), len(r1)) if r1.episode[i] == r1.episode[len(d_nar)]]
    assert [r1.previous[i] for i in rows] == [said[r1.step[i] - 1] if r1.step[i] else "" for i in rows]


def test_proprio_and_history_are_refused_for_qwen3vl_and_for_a_d_nar_without_them(tmp_path: Path) -> None:
    from vlasteer.errors import VlasteerError
    from vlasteer.phases.rundir import open_run
    from vlasteer.phases.sft import reads_history
    from vlasteer.phases.sft import state_dim

    with pytest.raises(ConfigError, match=r"sft\.proprio is for the builtin LFP"):
        SFTConfig(backend="qwen3vl", proprio=True)
    with pytest.raises(ConfigError, match=r"sft\.history is for the builtin LFP"):
        SFTConfig(backend="qwen3vl", history=True)
    with pytest.raises(ConfigError, match=r"sft\.history_dropout"):
        SFTConfig(history_dropout=-0.1)
    cfg = _tiny(tmp_path / "run", rounds=0)
    run = open_run(dataclasses.replace(cfg, sft=dataclasses.replace(cfg.sft, proprio=True)))
    old = LanguageDataset(
        np.zeros((2, 32, 32, 3), np.uint8), np.zeros((2, 32, 32, 3), np.uint8), ["t", "t"], ["a", "b"]
    )
    with pytest.raises(VlasteerError, match="rerun `vlasteer narrate`"):
        state_dim(run, old)
    history_run = open_run(
        dataclasses.replace(cfg, run=tmp_path / "h", sft=dataclasses.replace(cfg.sft, history=True))
    )
    with pytest.raises(VlasteerError, match=r"previous line.*rerun `vlasteer narrate`"):
        reads_history(history_run, old)


def test_rows_the_narrator_corrects_are_repeated_and_the_rest_kept_once() -> None:
    from vlasteer.phases.onpolicy import repeat_corrections

    rows = [
        {"target": "pick up the cube", "said": "pick up the cube"},
        {"target": "put the cube in the basket", "said": "pick up the cube"},  # corrected
        {"target": "pick up the cube"},  # no recorded prompt: never counted as a correction
    ]
    out, wrong = repeat_corrections(rows, 3)
    assert wrong == 1
    assert out[:3] == rows
    assert out[3:] == [rows[1], rows[1]]
    assert repeat_corrections(rows, 1) == (rows, 1)
    with pytest.raises(ConfigError, match="onpolicy_error_repeat"):
        SFTConfig(onpolicy_error_repeat=0)


def test_the_report_notes_each_lfp_setting_beyond_the_paper_that_a_run_turned_on() -> None:
    from vlasteer.phases.experiments.e1_success import lfp_notes

    assert lfp_notes(SFTConfig()) == []
    notes = lfp_notes(SFTConfig(proprio=True, history=True, history_dropout=0.5, onpolicy_error_repeat=3))
    assert len(notes) == 3
    assert all(n.startswith("Beyond the paper") for n in notes)
    assert "50%" in notes[1]
    assert "3 times" in notes[2]
    (tokens,) = lfp_notes(SFTConfig(initial_view=True))
    (channels,) = lfp_notes(SFTConfig(initial_view=True, initial_fusion="channels"))
    assert "sft.initial_view" in tokens
    assert "prompt tokens" in tokens
    assert "input channels of the agent encoder" in channels


@pytest.mark.parametrize("fusion", ["tokens", "channels"])
def test_with_initial_view_every_row_holds_its_episodes_first_view_and_every_lfp_reads_it(
    tmp_path: Path, fusion: str
) -> None:
    """``sft.initial_view``: each D_nar and round row carries the agent view of its episode's first replan step,
    π^Base and every π^SFT read it in the configured form, and the rounds' closed-loop rollouts (which hand it
    over) run."""
    from vlasteer.errors import VlasteerError
    from vlasteer.language_policy import load
    from vlasteer.phases.narrate import collect_exp
    from vlasteer.phases.narrate import narrate
    from vlasteer.phases.rundir import open_run
    from vlasteer.phases.sft import reads_initial_view
    from vlasteer.phases.sft import run_sft

    cfg = _tiny(tmp_path / "run", rounds=1)
    run = open_run(
        dataclasses.replace(cfg, sft=dataclasses.replace(cfg.sft, initial_view=True, initial_fusion=fusion))
    )
    collect_exp(run)
    narrate(run)
    d_nar = LanguageDataset.load(run.dataset("nar"))
    key = run.store.episodes("exp/cube_sort/viewpoint").sort_values("index").iloc[0]
    first = d_nar.episode == d_nar.episode.min()
    steps = run.store.load_steps(key["key"])
    assert first.sum() > 1
    for i in np.flatnonzero(first):
        np.testing.assert_array_equal(d_nar.initial_image[i], steps["agent_image"][0])
    run_sft(run)
    for name in ("base", "sft_round0", "sft"):
        lfp = load(run.checkpoint(name), device="cpu")
        assert lfp.config.initial_view is True, name
        assert lfp.config.initial_fusion == fusion, name
        assert hasattr(lfp.net.agent, "fuse") == (fusion == "channels"), name
    r1 = LanguageDataset.load(run.dataset("nar_round1"))
    assert r1.initial_image is not None
    assert len(r1) > len(d_nar)
    with pytest.raises(ConfigError, match=r"sft\.initial_view is for the builtin LFP"):
        SFTConfig(backend="qwen3vl", initial_view=True)
    old = dataclasses.replace(d_nar, initial_image=None)
    with pytest.raises(VlasteerError, match=r"first agent view.*rerun `vlasteer narrate`"):
        reads_initial_view(run, old)
