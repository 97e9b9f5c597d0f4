"""probe-vla's bookkeeping: held-out paired episode seeds, every variant, honest summary of the VLA's properties."""

from __future__ import annotations

import pytest

from vlasteer.errors import UnknownNameError
from vlasteer.vlas.builtin.probe import format_table
from vlasteer.vlas.builtin.probe import make_jobs
from vlasteer.vlas.builtin.probe import summarize
from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE


def test_jobs_cover_every_variant_on_the_same_held_out_seeds() -> None:
    from vlasteer.envs.tabletop import CONDITIONS

    jobs = make_jobs(["cube_sort"], None, episodes=3, seed=0)
    variants = {j.variant for j in jobs}
    assert {"nominal", "oracle", "sood1", "sood2", "sood3", "sood4"} <= variants
    assert set(CONDITIONS) - {"nominal"} <= variants
    seeds = {v: sorted(j.spec.seed for j in jobs if j.variant == v) for v in variants}
    assert len({tuple(s) for s in seeds.values()}) == 1  # paired across variants
    assert min(j.spec.seed for j in jobs) >= TRAIN_SEED_SPACE  # never a training demo's seed
    oracle = [j for j in jobs if j.variant == "oracle"]
    assert all(j.prompting == "oracle" and j.spec.condition == "nominal" for j in oracle)
    assert all(j.spec.perturbation == "sood2" for j in jobs if j.variant == "sood2")
    assert all(j.spec.condition == "lighting" for j in jobs if j.variant == "lighting")
    with pytest.raises(UnknownNameError, match="variant"):
        make_jobs(["cube_sort"], ["nomnal"], episodes=1, seed=0)


def test_summary_counts_the_properties_the_paper_needs() -> None:
    def row(task, variant, p, split="train"):
        return {
            "task": task,
            "split": split,
            "vla_subtask_data": True,
            "variant": variant,
            "episodes": 10,
            "successes": int(p * 10),
            "success_rate": p,
            "stderr": 0.1,
        }

    rows = [
        row("a", "nominal", 0.5),
        row("a", "oracle", 0.9),
        row("a", "sood1", 0.7),
        row("a", "viewpoint", 0.1),
        row("b", "nominal", 0.9),
        row("b", "oracle", 0.8),
        row("b", "sood1", 0.6),
        row("b", "viewpoint", 0.2),
        row("c", "nominal", 0.0, split="compose"),
    ]
    s = summarize(rows)
    assert s["train_tasks"] == 2
    assert s["nominal_in_30_80"] == 1
    assert s["oracle_better"] == 1
    assert (s["paraphrase_up"], s["paraphrase_down"]) == (1, 1)
    assert s["visual"]["viewpoint"]["lower_than_nominal"] == 2
    table = format_table(rows)
    assert "| a (train) | 0.50 ± 0.10 |" in table
