"""Seed blocks: development, evaluation and sealed never share a seed, evaluation keeps the seeds every run
used before blocks had names, a run directory keeps its block, and only ``--final`` reaches the sealed one."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.phases.narrate import exp_jobs
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.rundir import BLOCK_OFFSET
from vlasteer.phases.rundir import BLOCK_SPAN
from vlasteer.phases.rundir import MAX_RUN_SEED
from vlasteer.phases.rundir import STAGE_SLOT
from vlasteer.phases.rundir import STAGE_SLOT_SIZE
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import block_seed
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed
from vlasteer.phases.schema import SEED_BLOCKS
from vlasteer.phases.snapshot import load_snapshot
from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE


def test_every_stage_range_of_every_block_and_run_seed_is_disjoint_from_every_other() -> None:
    starts, owner = [], []
    for block in SEED_BLOCKS:
        for stage in STAGE_SLOT:
            for seed in range(MAX_RUN_SEED):
                starts.append(stage_seed(stage, seed, block))
                owner.append((block, stage, seed))
    starts_arr = np.array(starts, dtype=np.int64)
    order = np.argsort(starts_arr)
    gaps = np.diff(starts_arr[order])
    # sorted, each range [start, start + STAGE_SLOT_SIZE) ends before the next one begins
    assert gaps.min() >= STAGE_SLOT_SIZE, owner[int(order[int(np.argmin(gaps))])]
    assert starts_arr.min() >= TRAIN_SEED_SPACE + 1_000_000  # above the training demos and the probes' seeds
    assert starts_arr.max() + STAGE_SLOT_SIZE < 2**31  # an int32 RNG seed takes every one
    for block in SEED_BLOCKS:
        mine = np.array([s for s, o in zip(starts, owner, strict=True) if o[0] == block])
        assert mine.min() >= BLOCK_OFFSET[block]
        assert mine.max() + STAGE_SLOT_SIZE <= BLOCK_OFFSET[block] + BLOCK_SPAN


def test_no_block_but_evaluation_reaches_the_vla_training_seeds_or_another_blocks_span() -> None:
    spans = sorted((BLOCK_OFFSET[b], BLOCK_OFFSET[b] + BLOCK_SPAN) for b in SEED_BLOCKS)
    assert all(a_end <= b_start for (_, a_end), (b_start, _) in itertools.pairwise(spans))
    for block in ("development", "sealed"):
        assert block_seed(0, block) >= TRAIN_SEED_SPACE
        assert BLOCK_OFFSET["evaluation"] + BLOCK_SPAN <= block_seed(0, block)
    # a bench's fixed seed moves with the block and stays in that block's span
    assert block_seed(900_000, "evaluation") == 900_000
    assert block_seed(900_000, "development") == 500_900_000
    assert block_seed(600_000, "sealed") == 1_000_600_000
    with pytest.raises(ConfigError, match="span"):
        block_seed(BLOCK_SPAN, "evaluation")


def test_evaluation_block_is_todays_seeds_exactly() -> None:
    # TRAIN_SEED_SPACE + 1e6 * (1 + seed) + 1e5 * slot, slots exp 0 search 1 rft 2 calibrate 3 evaluate 4 fit_head 5
    assert stage_seed("exp", 0, "evaluation") == 2_000_000
    assert stage_seed("search", 0, "evaluation") == 2_100_000
    assert stage_seed("rft", 1, "evaluation") == 3_200_000
    assert stage_seed("calibrate", 0, "evaluation") == 2_300_000
    assert stage_seed("evaluate", 0, "evaluation") == 2_400_000
    assert stage_seed("fit_head", 3, "evaluation") == 5_500_000
    assert (
        stage_seed("evaluate", 0, "evaluation") + 40_000 == 2_440_000
    )  # bench/training_condition.py's first
    assert stage_seed("exp", 0, "development") == 502_000_000
    assert stage_seed("exp", 0, "sealed") == 1_002_000_000
    assert PRESETS["demo"].seed_block == "evaluation"  # `vlasteer demo` rolls out what it always did


def test_a_run_seed_outside_the_blocks_range_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match=f"0 .. {MAX_RUN_SEED - 1}"):
        stage_seed("exp", MAX_RUN_SEED, "evaluation")
    with pytest.raises(ConfigError, match="seed must be"):
        stage_seed("exp", -1, "evaluation")


def test_a_stage_rolls_out_in_the_runs_block(tmp_path: Path) -> None:
    cfg = replace(PRESETS["quick"], run=tmp_path / "r")
    for block in ("development", "evaluation"):
        jobs = exp_jobs(RunDir(replace(cfg, seed_block=block)))
        seeds = [s.seed for j in jobs for s in j.specs]
        assert min(seeds) == stage_seed("exp", 0, block)
        assert max(seeds) < stage_seed("exp", 0, block) + STAGE_SLOT_SIZE


def test_the_block_is_a_checked_config_field() -> None:
    with pytest.raises(UnknownNameError, match=r"seed block 'seald'\. Did you mean 'sealed'"):
        replace(PRESETS["quick"], seed_block="seald")


def test_resuming_a_run_with_another_block_is_an_error(tmp_path: Path) -> None:
    cfg = replace(PRESETS["quick"], run=tmp_path / "r", seed_block="development")
    open_run(cfg)
    assert load_snapshot(tmp_path / "r" / "config.json").seed_block == "development"
    with pytest.raises(ConfigError, match=r"'development' seed block.*'evaluation'"):
        open_run(replace(cfg, seed_block="evaluation"))
    # the stage commands start from the snapshot, so a flag for another block is the same error
    with pytest.raises(ConfigError, match="never mixes seed blocks"):
        open_run(stage_config(["--run", str(tmp_path / "r"), "--seed-block", "evaluation"], "t", "t"))
    assert open_run(stage_config(["--run", str(tmp_path / "r")], "t", "t")).config.seed_block == "development"


def test_a_snapshot_from_before_seed_blocks_resumes_on_evaluation_only(tmp_path: Path) -> None:
    open_run(replace(PRESETS["quick"], run=tmp_path / "r"))
    path = tmp_path / "r" / "config.json"
    data = json.loads(path.read_text())
    del data["seed_block"]
    path.write_text(json.dumps(data))
    assert open_run(stage_config(["--run", str(tmp_path / "r")], "t", "t")).config.seed_block == "evaluation"
    data = json.loads(path.read_text())
    del data["seed_block"]
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="'evaluation' seed block"):
        open_run(replace(PRESETS["quick"], run=tmp_path / "r", seed_block="development"))


def test_only_final_selects_the_sealed_block(tmp_path: Path) -> None:
    run = str(tmp_path / "r")
    with pytest.raises(ConfigError, match="only final runs"):
        stage_config(["--run", run, "--preset", "quick", "--seed-block", "sealed"], "t", "t")
    cfg = stage_config(["--run", run, "--preset", "quick"], "t", "t", final=True)
    assert cfg.seed_block == "sealed"
    with pytest.raises(ConfigError, match="only final runs"):
        open_run(cfg)  # the Python API too: only a final run opens a sealed run directory
    open_run(cfg, final=True)
    # a stage command on a sealed run would look at sealed results without a ledger line
    with pytest.raises(ConfigError, match="--final"):
        stage_config(["--run", run], "vlasteer evaluate", "t")
    assert stage_config(["--run", run], "t", "t", final=True).seed_block == "sealed"
