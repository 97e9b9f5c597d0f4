"""bench/lfp_levers_plot.py: the π^SFT levers' picture is drawn from the lfp_seeds result files as they are."""

from __future__ import annotations

import json

import pytest


@pytest.fixture(scope="module")
def bench(load_bench):
    return load_bench("lfp_levers_plot")


def test_each_row_carries_its_result_files_per_seed_and_over_seeds_numbers(bench, tmp_path):
    spec = "a third round=lfp_seeds_r3_development.json:r3:default"
    out = tmp_path / "levers.png"
    rows = bench.main(
        ["--row", spec, "--row", "fourth=lfp_seeds_r4_development.json:r4:r3", "--out", str(out)]
    )
    stored = json.loads((bench.RESULTS / "lfp_seeds_r3_development.json").read_text())["arms"]["r3"][
        "minus_default"
    ]
    assert rows[0].label == "a third round"
    assert rows[0].per_seed == {s: v["mean"] for s, v in stored["per_seed"].items()}
    assert (rows[0].lo, rows[0].hi, rows[0].verdict) == (
        stored["over_seeds"]["lo"],
        stored["over_seeds"]["hi"],
        stored["over_seeds"]["verdict"],
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_row_that_names_a_missing_file_or_pairing_says_what_exists(bench, tmp_path):
    with pytest.raises(SystemExit, match=r"has no r3 - nothing; it has .*r3:default"):
        bench.parse_row("x=lfp_seeds_r3_development.json:r3:nothing")
    with pytest.raises(SystemExit, match="no result file"):
        bench.parse_row(f"x={tmp_path / 'missing.json'}:a:b")
    with pytest.raises(SystemExit, match="LABEL=FILE:ARM:REFERENCE"):
        bench.parse_row("no-equals-sign")
