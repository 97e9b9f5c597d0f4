"""The quick pipeline run that tests/phases/test_pipeline_quick.py and test_benches_quick.py share."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vlasteer.phases.pipeline import main as pipeline_main


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    import torch

    torch.set_num_threads(1)
    run = tmp_path_factory.mktemp("quick") / "run"
    # E5 distilled is on in the paper preset only; here it runs on quick sizes, stopped and resumed too
    args = ["--preset", "quick", "--run", str(run), "--no-progress", "--evaluate.ablation.distilled"]
    assert pipeline_main([*args, "--stop-after", "sft"]) == 0
    first = json.loads((run / "stages.json").read_text())
    keys_after_sft = _store_keys(run)
    assert pipeline_main(args) == 0
    full = json.loads((run / "stages.json").read_text())
    keys_full = _store_keys(run)
    assert pipeline_main(args) == 0  # everything finished: a no-op
    again = json.loads((run / "stages.json").read_text())
    return {
        "run": run,
        "first": first,
        "full": full,
        "again": again,
        "keys_after_sft": keys_after_sft,
        "keys_full": keys_full,
        "keys_again": _store_keys(run),
    }


def _store_keys(run: Path) -> list[str]:
    import pandas as pd

    parts = list((run / "store" / "episodes").glob("*.parquet"))
    return list(pd.concat([pd.read_parquet(p) for p in parts])["key"]) if parts else []
