"""``phases/row_fit.py``: an LFP's fit on its own training rows, and ``sft.fit_target``'s train-on-until-it-fits
rule, which leaves an LFP that fits at once exactly as it was."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.phases import row_fit
from vlasteer.phases.schema import SFTConfig


class RowLFP:
    """Says the lines of ``lines`` by row number (read from the image); records each batch's size."""

    def __init__(self, lines):
        self.lines = lines
        self.batches = []

    def generate(self, observations, tasks):
        self.batches.append(len(tasks))
        return [self.lines[int(i)] for i in observations["agent_image"][:, 0, 0, 0]]


def dataset(tasks, targets) -> LanguageDataset:
    images = np.zeros((len(tasks), 8, 8, 3), np.uint8)
    images[:, 0, 0, 0] = np.arange(len(tasks))
    return LanguageDataset(images, images.copy(), list(tasks), list(targets))


def test_rows_are_decoded_in_batches_in_order_and_scored_per_task(monkeypatch) -> None:
    monkeypatch.setattr(row_fit, "BATCH", 2)
    data = dataset(["mug", "mug", "mug", "cube", "cube"], ["a", "b", "a", "c", "c"])
    lfp = RowLFP(["a", "a", "a", "c", "x"])
    lines = row_fit.said(lfp, data)
    assert list(lines) == ["a", "a", "a", "c", "x"]
    assert lfp.batches == [2, 2, 1]
    assert row_fit.task_fit(lines, data) == {"cube": 0.5, "mug": pytest.approx(2 / 3)}


def checkpoint(path: Path, value: float) -> Path:
    """A stand-in LFP folder the lfps package counts as complete, whose 'fit' is ``value``."""
    from vlasteer.language_policy import MANIFEST
    from vlasteer.lfps import SUMMARY

    path.mkdir(parents=True)
    (path / MANIFEST).write_text("{}")
    (path / SUMMARY).write_text("{}")
    (path / "fit").write_text(str(value))
    return path


def run_fit(tmp_path: Path, start: float, gains: list[float], *, target=0.9, chunks=2):
    measured, trained = [], []

    def measure(lfp: Path) -> dict[str, float]:
        measured.append(lfp.name)
        return {"mug": float((lfp / "fit").read_text()), "cube": 1.0}

    def train_more(init: Path, out: Path) -> None:  # like train_lfp: a complete ``out`` is returned as is
        if out.exists():
            return
        trained.append((init.name, out.name))
        k = int(out.name.removeprefix("sft_fit"))
        checkpoint(out, float((init / "fit").read_text()) + gains[k - 1])

    history = row_fit.fit_until(
        checkpoint(tmp_path / "sft_round3", start)
        if not (tmp_path / "sft_round3").exists()
        else tmp_path / "sft_round3",
        tmp_path / "sft",
        lambda k: tmp_path / f"sft_fit{k}",
        target=target,
        chunks=chunks,
        measure=measure,
        train_more=train_more,
        record=tmp_path / "sft_fit.json",
    )
    return history, measured, trained


def test_an_lfp_that_fits_is_kept_as_it_is(tmp_path: Path) -> None:
    history, measured, trained = run_fit(tmp_path, 0.95, [])
    assert trained == []
    assert measured == ["sft_round3"]
    assert [h["min"] for h in history] == [0.95]
    assert (tmp_path / "sft" / "fit").read_text() == "0.95"  # sft is the round's LFP, copied
    assert json.loads((tmp_path / "sft_fit.json").read_text())["kept"] == "sft_round3"


def test_it_trains_on_until_every_task_fits_and_no_further(tmp_path: Path) -> None:
    history, _, trained = run_fit(tmp_path, 0.7, [0.1, 0.15, 0.5])
    assert trained == [("sft_round3", "sft_fit1"), ("sft_fit1", "sft_fit2")]
    assert [round(h["min"], 2) for h in history] == [0.7, 0.8, 0.95]
    assert (tmp_path / "sft" / "fit").read_text() == str(0.7 + 0.1 + 0.15)
    # rerun: nothing is measured or trained again
    again, measured, retrained = run_fit(tmp_path, 0.7, [0.1, 0.15, 0.5])
    assert (again, measured, retrained) == (history, [], [])


def test_a_rerun_with_a_higher_target_decides_again(tmp_path: Path) -> None:
    run_fit(tmp_path, 0.7, [0.25, 0.04], target=0.9)
    assert json.loads((tmp_path / "sft_fit.json").read_text())["kept"] == "sft_fit1"
    history, _, trained = run_fit(tmp_path, 0.7, [0.25, 0.04], target=0.97)
    assert [round(h["min"], 2) for h in history] == [0.7, 0.95, 0.99]
    assert trained == [("sft_fit1", "sft_fit2")]  # sft_fit1 was written already: train_lfp would reuse it
    assert json.loads((tmp_path / "sft_fit.json").read_text())["kept"] == "sft_fit2"


def test_it_stops_after_fit_chunks_fine_tunes_even_below_the_target(tmp_path: Path) -> None:
    history, _, trained = run_fit(tmp_path, 0.5, [0.01, 0.01, 0.01], chunks=1)
    assert trained == [("sft_round3", "sft_fit1")]
    assert len(history) == 2
    assert json.loads((tmp_path / "sft_fit.json").read_text())["kept"] == "sft_fit1"


def test_fit_settings_are_checked() -> None:
    with pytest.raises(ConfigError, match=r"sft\.fit_target"):
        SFTConfig(fit_target=1.5)
    with pytest.raises(ConfigError, match=r"sft\.fit_chunks"):
        SFTConfig(fit_chunks=-1)


@pytest.mark.parametrize("fits", [False, True])
def test_in_the_sft_stage_the_rule_decides_which_lfp_is_checkpoints_sft(
    tmp_path: Path, monkeypatch, fits: bool
) -> None:
    """Below the target: one more fine-tune (``sft_fit1``) becomes ``sft``. Met at once: ``sft`` is the last
    round's LFP byte for byte, as without the rule. (The fit is pinned: a 2-step LFP fits nothing.)"""
    from test_onpolicy import _tiny

    from vlasteer.phases.narrate import collect_exp
    from vlasteer.phases.narrate import narrate
    from vlasteer.phases.rundir import open_run
    from vlasteer.phases.sft import run_sft

    decoded = []

    def pinned(lines, data):
        decoded.append(len(lines))
        return dict.fromkeys(set(data.task), 1.0 if fits else 0.0)

    monkeypatch.setattr(row_fit, "task_fit", pinned)
    cfg = _tiny(tmp_path / "run", rounds=1)
    run = open_run(dataclasses.replace(cfg, sft=dataclasses.replace(cfg.sft, fit_target=0.9, fit_chunks=1)))
    collect_exp(run)
    narrate(run)
    out = run_sft(run)
    rows = len(LanguageDataset.load(run.dataset("nar_round1")))
    fit = out["rounds"][-1]["fit"]
    assert decoded == [rows] * len(fit)  # every row of the last round's training set is decoded
    kept = "sft_round1" if fits else "sft_fit1"
    assert [h["checkpoint"] for h in fit] == (["sft_round1"] if fits else ["sft_round1", "sft_fit1"])
    assert run.checkpoint("sft_fit1").exists() != fits
    model = (run.checkpoint("sft") / "model.pt").read_bytes()
    assert model == (run.checkpoint(kept) / "model.pt").read_bytes()
    assert run.stages()["sft"]["rounds"][-1]["fit"] == fit


def test_the_report_says_when_the_rule_was_on() -> None:
    from vlasteer.phases.experiments.e1_success import lfp_notes

    assert lfp_notes(SFTConfig()) == []
    (note,) = lfp_notes(SFTConfig(fit_target=0.9, fit_chunks=2))
    assert "Beyond the paper" in note
    assert "sft.fit_target" in note
    assert "90%" in note
