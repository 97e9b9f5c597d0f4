"""RFT's distillation rule (``rft.distil``) and π^SFT closed loop as a search arm (``search.sft_arm``).

The fast tests pin the rule on hand-made search results; the slow one runs the quick preset through rft
with both switches on and checks, against values recomputed here from the run's own files, that the arm
was searched on the candidates' seeds, and that exactly the contexts the rule keeps were distilled.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from vlasteer.phases.rft import distilled


def _entry(delta: float, se: float) -> dict:
    return {"task": "t", "context": "viewpoint/nominal", "delta_hat": delta, "delta_se": se}


@pytest.mark.parametrize(
    ("delta", "se", "rule", "want"),
    [
        (-0.3, 0.1, "all", True),
        (0.05, 0.2, "positive", True),
        (0.0, 0.0, "positive", False),
        (-0.01, 0.0, "positive", False),
        (0.05, 0.2, "lcb", False),  # positive, but 0.05 - 1.96 * 0.2 < 0
        (0.5, 0.1, "lcb", True),
        (0.196, 0.1, "lcb", False),  # exactly on the bound is not above it
    ],
)
def test_the_rule_keeps_what_it_says(delta: float, se: float, rule: str, want: bool) -> None:
    assert distilled(_entry(delta, se), rule) is want


def test_an_unknown_rule_is_an_error_that_lists_the_rules() -> None:
    from vlasteer.errors import UnknownNameError
    from vlasteer.phases.schema import RFTConfig

    with pytest.raises(UnknownNameError, match="all, lcb, positive"):
        RFTConfig(distil="best")


@pytest.mark.slow
def test_quick_search_with_the_sft_arm_and_the_lcb_rule(tmp_path: Path) -> None:
    import pandas as pd
    import torch

    from vlasteer.phases.pipeline import main as pipeline_main
    from vlasteer.phases.search import SFT_ARM

    torch.set_num_threads(1)
    run = tmp_path / "run"
    args = [
        "--preset",
        "quick",
        "--run",
        str(run),
        "--no-progress",
        "--search.sft-arm",
        "--rft.distil",
        "lcb",
    ]
    assert pipeline_main([*args, "--stop-after", "rft"]) == 0
    results = json.loads((run / "search" / "results.json").read_text())
    parts = list((run / "store" / "episodes").glob("*.parquet"))
    store = pd.concat([pd.read_parquet(p) for p in parts])
    for s in results["searches"]:
        arms = {c["id"]: c for c in s["candidates"]}
        assert SFT_ARM in arms
        assert arms[SFT_ARM]["pulls"] > 0
        # the arm ran π^SFT closed loop on the same seeds as the open-loop candidates (paired)
        jobs = store[
            store["job"].str.contains(f"/{s['task']}/") & store["job"].str.startswith("search/trajectory")
        ]
        sft_seeds = set(jobs[jobs["job"].str.contains(SFT_ARM)]["seed"])
        seed_seeds = set(jobs[jobs["job"].str.endswith("/seed")]["seed"])
        k = min(len(sft_seeds), len(seed_seeds))
        assert k > 0
        assert sorted(sft_seeds)[:k] == sorted(seed_seeds)[:k]
        assert s["best_source"] == ("sft_closed_loop" if s["best"] == SFT_ARM else "open_loop")
    info = json.loads((run / "datasets" / "D_rft.json").read_text())
    kept = {
        (s["task"], s["context"])
        for s in results["searches"]
        if s["delta_hat"] - 1.96 * (s["delta_se"] or 0) > 0
    }
    assert {(p["task"], p["context"]) for p in info["pairs"]} == kept
    assert {(p["task"], p["context"]) for p in info["not_distilled"]} == {
        (s["task"], s["context"]) for s in results["searches"]
    } - kept
    if not kept:  # nothing passed the rule: π^RFT is π^SFT, file for file
        sft, rft = run / "checkpoints" / "sft", run / "checkpoints" / "rft"
        for f in sft.rglob("*"):
            if f.is_file():
                assert (rft / f.relative_to(sft)).read_bytes() == f.read_bytes()
    else:
        assert info["rows"] > 0
        assert not math.isnan(info["train"]["final_loss"])
