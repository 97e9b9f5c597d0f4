"""bench/narration_accuracy.py's split of wrong labels: at a subtask change (lag or lead) or elsewhere."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


@pytest.fixture(scope="module")
def bench(load_bench):
    return load_bench("narration_accuracy")


def test_steps_next_to_a_subtask_change_are_near_the_boundary(bench):
    truth = ["pick a", "pick a", "pick a", "put a", "put a", "pick b"]
    assert bench.near_boundary(truth).tolist() == [False, False, True, True, True, True]
    assert bench.near_boundary(["pick a"]).tolist() == [False]
    assert bench.near_boundary([]).tolist() == []


def test_a_lagging_label_counts_at_the_boundary_and_a_misread_scene_does_not(bench):
    lag = SimpleNamespace(
        prompts=["pick a", "pick a", "pick a", "pick a", "put a", "put a"],
        subtasks=["pick a", "pick a", "pick a", "put a", "put a", "put a"],
    )  # says the old subtask one step too long
    misread = SimpleNamespace(prompts=["pick b"] * 4, subtasks=["pick a"] * 4)  # wrong from the first frame
    out = bench.error_breakdown([lag])
    assert out["wrong_labels"] == 1
    assert out["errors_at_boundary"] == 1.0
    out = bench.error_breakdown([lag, misread])
    assert out["wrong_labels"] == 5
    assert out["errors_at_boundary"] == pytest.approx(1 / 5)
    assert out["confusions"][0] == {"subtask": "pick a", "said": "pick b", "count": 4}
    assert out["confusions"][1] == {"subtask": "put a", "said": "pick a", "count": 1}


def test_no_wrong_labels_gives_no_share(bench):
    right = SimpleNamespace(prompts=["pick a", "put a"], subtasks=["pick a", "put a"])
    out = bench.error_breakdown([right])
    assert out["wrong_labels"] == 0
    assert np.isnan(out["errors_at_boundary"])
    assert out["confusions"] == []
