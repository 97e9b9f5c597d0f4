"""bench/narration_fit.py: an LFP's open-loop label accuracy on its own training rows, per task and round."""

from __future__ import annotations

import numpy as np
import pytest

from vlasteer.language_dataset import LanguageDataset


@pytest.fixture(scope="module")
def bench(load_bench):
    return load_bench("narration_fit")


def dataset(tasks, targets, episodes) -> LanguageDataset:
    n = len(tasks)
    images = np.zeros((n, 8, 8, 3), np.uint8)
    return LanguageDataset(images, images.copy(), tasks, targets, episode=np.asarray(episodes, np.int64))


def test_accuracy_is_split_by_task_and_by_the_round_a_row_came_from(bench):
    data = dataset(
        ["mug", "mug", "mug", "mug", "cube", "cube"],
        ["pick up the chips", "pick up the chips", "pick up the mug", "pick up the chips", "a", "b"],
        [0, 1, 1_000_000, 2_000_003, 5, 1_000_001],
    )
    said = ["pick up the mug", "pick up the chips", "pick up the mug", "pick up the mug", "a", "b"]
    rows = {r["task"]: r for r in bench.fit_table(np.asarray(said, dtype=object), data)}
    assert rows["mug"]["accuracy"] == pytest.approx(0.5)
    assert rows["mug"]["by_round"] == {"0": 0.5, "1": 1.0, "2": 0.0}
    assert rows["mug"]["confusions"] == [
        {"label": "pick up the chips", "said": "pick up the mug", "count": 2}
    ]
    assert rows["cube"] == {
        "task": "cube",
        "rows": 2,
        "accuracy": 1.0,
        "by_round": {"0": 1.0, "1": 1.0},
        "confusions": [],
    }


def test_the_default_dataset_is_the_last_round_and_a_missing_one_is_named(bench, tmp_path, capsys):
    (tmp_path / "datasets").mkdir()
    assert bench.last_dataset(tmp_path) == "nar"
    for r in (1, 2, 10):
        (tmp_path / "datasets" / f"D_nar_round{r}.npz").write_bytes(b"")
    assert bench.last_dataset(tmp_path) == "nar_round10"
    with pytest.raises(SystemExit):
        bench.main(["--run", str(tmp_path), "--dataset", "rft"])
    assert "D_rft.npz does not exist; check --run and --dataset" in capsys.readouterr().err
