"""RFT's replay rows (``rft.replay``): π^SFT's own training rows beside D_RFT, from instructions it lacks.

Hand-made datasets in a run directory; the rows must come from π^SFT's last training set, never repeat,
never share an instruction with D_RFT, and scale with D_RFT.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.rft import replay_rows
from vlasteer.phases.rft import sft_dataset_name
from vlasteer.phases.rft import training_set
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.schema import RFTConfig


def _rows(tasks: list[str], tag: str) -> LanguageDataset:
    n = len(tasks)
    img = np.zeros((n, 8, 8, 3), np.uint8)
    img[:, 0, 0, 0] = np.arange(n)  # each row's image says which row it is
    return LanguageDataset(img, img.copy(), tasks, [f"{tag} {i}" for i in range(n)], episode=np.arange(n))


def _run(tmp_path: Path, replay: float, rounds: int = 2) -> RunDir:
    cfg = PRESETS["quick"]
    cfg = replace(
        cfg,
        run=tmp_path,
        rft=replace(cfg.rft, replay=replay),
        sft=replace(cfg.sft, onpolicy_rounds=rounds),
    )
    run = RunDir(cfg)
    # D_nar is the first set; π^SFT last trained on the final round's, which holds more rows
    _rows(["pick a"] * 4 + ["pick b"] * 4, "nar").save(run.dataset("nar"))
    last = _rows(["pick a"] * 6 + ["pick b"] * 6 + ["pick c"] * 6, "round")
    last.save(run.dataset(f"nar_round{rounds}"))
    return run


def test_replay_rows_come_from_sfts_last_set_and_other_instructions(tmp_path: Path) -> None:
    run = _run(tmp_path, replay=1.0)
    d_rft = _rows(["pick a"] * 5, "rft")
    extra = replay_rows(run, d_rft)
    assert extra is not None
    assert len(extra) == 5  # one per D_RFT row
    assert set(extra.task) <= {"pick b", "pick c"}  # nothing D_RFT was told
    assert all(t.startswith("round ") for t in extra.target)  # the final round's rows, not D_nar's
    assert len(set(extra.target)) == 5  # drawn without replacement
    again = replay_rows(run, d_rft)
    assert extra.target == again.target  # the run's seed decides the draw


def test_the_training_set_is_d_rft_then_its_replay(tmp_path: Path) -> None:
    run = _run(tmp_path, replay=2.0)
    d_rft = _rows(["pick a"] * 3, "rft")
    data, summary = training_set(run, d_rft)
    assert len(data) == 9
    assert data.target[:3] == d_rft.target
    assert summary["rows"] == 6
    assert summary["from"] == "nar_round2"
    assert summary["instructions"] == sorted(set(data.task[3:]))


def test_replay_takes_what_there_is_and_nothing_when_off(tmp_path: Path) -> None:
    run = _run(tmp_path, replay=10.0)
    d_rft = _rows(["pick a"] * 3, "rft")
    assert len(replay_rows(run, d_rft)) == 12  # only 12 rows of other instructions exist
    everything = _rows(["pick a", "pick b", "pick c"], "rft")
    assert replay_rows(run, everything) is None  # every instruction distilled: nothing to keep
    off = _run(tmp_path / "off", replay=0.0)
    data, summary = training_set(off, d_rft)
    assert data is d_rft
    assert summary == {"rows": 0}


def test_without_onpolicy_rounds_replay_draws_from_d_nar(tmp_path: Path) -> None:
    run = _run(tmp_path, replay=1.0, rounds=0)
    assert sft_dataset_name(run) == "nar"
    extra = replay_rows(run, _rows(["pick a"] * 2, "rft"))
    assert set(extra.task) == {"pick b"}
    assert all(t.startswith("nar ") for t in extra.target)


def test_a_negative_replay_is_an_error_that_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"rft\.replay"):
        RFTConfig(replay=-0.5)
