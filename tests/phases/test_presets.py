"""The pipeline config: presets validate, the run-directory snapshot round-trips, stages read it back."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.presets import CalibrateConfig
from vlasteer.phases.presets import ExpConfig
from vlasteer.phases.presets import PipelineConfig
from vlasteer.phases.presets import from_dict
from vlasteer.phases.presets import load_snapshot
from vlasteer.phases.presets import parse_context
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_round_trips_through_the_snapshot(tmp_path: Path, name: str) -> None:
    cfg = PRESETS[name]
    write_json(tmp_path / "config.json", cfg)
    assert load_snapshot(tmp_path / "config.json") == cfg


def test_paper_preset_has_the_papers_sizes() -> None:
    p = PRESETS["paper"]
    assert p.exp.rollouts == 50
    assert p.search.candidates == 16
    assert (p.search.arm.initial_rollouts, p.search.arm.keep_top, p.search.arm.extra_rollouts) == (25, 8, 75)
    assert p.rft.rollouts == 50
    assert p.calibrate.rollouts == 20
    assert p.calibrate.alpha == 0.1
    assert p.evaluate.rollouts == 50


def test_a_stage_command_starts_from_the_runs_snapshot(tmp_path: Path) -> None:
    run = tmp_path / "run"
    quick = PRESETS["quick"]
    open_run(from_dict(PipelineConfig, {**_plain(quick), "run": str(run)}))
    cfg = stage_config(["--run", str(run), "--calibrate.alpha", "0.3"], "vlasteer calibrate", "x")
    assert cfg.exp == quick.exp  # from the snapshot, not the default demo preset
    assert cfg.calibrate.alpha == 0.3  # the flag overrides one field


def test_a_stage_command_needs_a_run_directory() -> None:
    with pytest.raises(ConfigError, match="--run DIR"):
        stage_config([], "vlasteer search", "x")


def test_bad_values_name_the_field() -> None:
    with pytest.raises(UnknownNameError, match="viewpiont"):
        ExpConfig(condition="viewpiont")
    with pytest.raises(ConfigError, match=r"calibrate\.alpha"):
        CalibrateConfig(alpha=1.5)
    with pytest.raises(UnknownNameError):
        parse_context("viewpoint/sood9")
    assert parse_context("lighting") == ("lighting", "nominal")


def test_stage_seed_blocks_never_overlap_each_other_or_the_vla_training_seeds() -> None:
    from vlasteer.vlas.builtin.train import TRAIN_SEED_SPACE

    firsts = sorted(stage_seed(s, 0) for s in ("exp", "search", "rft", "calibrate", "evaluate"))
    assert firsts[0] >= TRAIN_SEED_SPACE
    assert all(b - a >= 100_000 for a, b in itertools.pairwise(firsts))
    assert stage_seed("evaluate", 1) > stage_seed("evaluate", 0) + 500_000


def _plain(cfg: PipelineConfig) -> dict:
    from vlasteer.config import to_jsonable

    return to_jsonable(cfg)
