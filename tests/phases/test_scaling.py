"""E3's data subsets and training lengths (``phases/experiments/e3_scaling.py``) on a hand-made D_RFT.

The end-to-end E3 (training, closed-loop evaluation, the report) runs in test_pipeline_quick.py.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from vlasteer.config import write_json
from vlasteer.errors import ConfigError
from vlasteer.language_dataset import LanguageDataset
from vlasteer.phases.experiments import e3_scaling as scaling
from vlasteer.phases.presets import PRESETS
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.schema_evaluate import EvaluateConfig
from vlasteer.phases.schema_evaluate import ScalingConfig

# two (task, context) pairs; pair 0 has 3 successful episodes of 4 replan steps, pair 1 only 2 of 3 steps
EPISODES = {(0, 0): 4, (0, 1): 4, (0, 2): 4, (1, 0): 3, (1, 1): 3}


def _run(tmp_path: Path, sizes: tuple[int, ...] = (1, 3), k: int = 3) -> RunDir:
    base = PRESETS["quick"]
    cfg = dataclasses.replace(
        base,
        run=tmp_path / "run",
        rft=dataclasses.replace(base.rft, rollouts=k),
        evaluate=dataclasses.replace(
            base.evaluate, scaling=dataclasses.replace(base.evaluate.scaling, sizes=sizes)
        ),
    )
    run = RunDir(cfg)
    img = np.zeros((8, 8, 3), np.uint8)
    rows = [
        {
            "agent_image": img,
            "wrist_image": img,
            "task": f"task {pair}",
            "target": f"say {pair}/{rank}/{t}",
            "episode": pair * 10_000 + rank,
            "step": t,
        }
        for (pair, rank), steps in EPISODES.items()
        for t in range(steps)
    ]
    LanguageDataset.from_rows(rows).save(run.dataset("rft"))
    pairs = [
        {
            "task": f"task {p}",
            "context": "viewpoint/nominal",
            "keys": [f"k{p}{r}" for (q, r) in EPISODES if q == p],
        }
        for p in (0, 1)
    ]
    write_json(run.path("datasets", "D_rft.json"), {"rows": len(rows), "pairs": pairs})
    return run


def test_subsets_are_the_first_s_successes_of_every_pair(tmp_path: Path) -> None:
    run = _run(tmp_path)
    assert scaling.subset_keys(run, 1) == ["k00", "k10"]
    assert scaling.subset_keys(run, 2) == ["k00", "k01", "k10", "k11"]
    assert scaling.subset_keys(run, 3) == ["k00", "k01", "k02", "k10", "k11"]  # pair 1 had only 2
    rows = scaling.rft_rows(run, 1)
    data = LanguageDataset.load(run.dataset("rft"))
    assert sorted({data.target[i].rsplit("/", 1)[0] for i in rows}) == ["say 0/0", "say 1/0"]
    assert len(rows) == 4 + 3
    # nested: every row of a smaller subset is in the larger one
    assert set(rows) <= set(scaling.rft_rows(run, 2))


def test_training_steps_scale_with_the_data(tmp_path: Path) -> None:
    """A fixed number of epochs: a subset gets the full model's steps times its share of the rows."""
    run = _run(tmp_path)
    full = run.config.rft.train.total_steps(18)
    steps_1, rows_1 = scaling.rft_steps(run, 1)
    steps_3, rows_3 = scaling.rft_steps(run, 3)
    assert (rows_1, rows_3) == (7, 18)
    assert steps_3 == full  # s = K': the run's own π^RFT, reused
    assert steps_1 == int(np.ceil(full * 7 / 18))
    assert 1 <= steps_1 < steps_3


def test_a_size_above_k_prime_is_a_config_error_naming_the_fix(tmp_path: Path) -> None:
    run = _run(tmp_path, sizes=(1, 5), k=3)
    with pytest.raises(ConfigError, match=r"rft\.rollouts"):
        scaling.check_sizes(run)


def test_a_setting_outside_the_benchmark_is_named(tmp_path: Path) -> None:
    from vlasteer.errors import UnknownNameError

    run = _run(tmp_path)
    # the whole config is checked against the benchmark when it is built, before any stage runs
    with pytest.raises(UnknownNameError, match="viewpoint_distractors"):  # the did-you-mean
        dataclasses.replace(
            run.config,
            evaluate=dataclasses.replace(
                run.config.evaluate,
                scaling=dataclasses.replace(run.config.evaluate.scaling, visual="viewpoint_distractor"),
            ),
        )


def test_sizes_must_be_increasing_and_positive() -> None:
    for bad in ((3, 1), (0, 2), (2, 2)):
        with pytest.raises(ConfigError, match=r"scaling\.sizes"):
            ScalingConfig(sizes=bad)
    assert EvaluateConfig().scaling.sizes == (10, 30, 50)  # the paper's sizes


def test_settings_are_nominal_visual_semantic(tmp_path: Path) -> None:
    run = _run(tmp_path)
    scene = run.config.exp.condition
    e = run.config.evaluate
    assert scaling.settings(run) == {
        "nominal": (scene, "nominal"),
        "visual": (e.scaling.visual, "nominal"),
        "semantic": (scene, e.scaling.semantic),
    }
