"""Claims on synthetic runs with known truth: a true effect is held, a null effect is not resolved in at
least 90 % of seeded draws, a reversed effect is contradicted; and each verdict equals the one
computed independently (``claim_truth``)."""

from __future__ import annotations

import numpy as np
import pytest
from claim_truth import expected

from vlasteer.report.claims import CONTRADICTED
from vlasteer.report.claims import HELD
from vlasteer.report.claims import NOT_RESOLVED
from vlasteer.report.claims import evaluate_claims
from vlasteer.results import Episodes
from vlasteer.results import Experiment

CONDITIONS = ("viewpoint", "nominal")
TASKS = ("cube_sort", "marker_block")


def e1_run(rng: np.random.Generator, p_vla: float, p_rft: float, seeds: int = 40) -> dict[str, Experiment]:
    """E1 with independent per-episode outcomes (no shared randomness: the hardest case for pairing)."""
    records = []
    for cond in CONDITIONS:
        for task in TASKS:
            ids = tuple(range(seeds))
            for arm, p in (("vla", p_vla), ("rft", p_rft)):
                success = tuple(rng.random(seeds) < p)
                length = tuple(int(x) for x in rng.integers(60, 120, seeds))
                records.append(Episodes(arm, cond, "nominal", task, ids, success, length))
    exp = Experiment("E1", "E1", series={"episodes": records, "id_conditions": ["viewpoint"]})
    return {"E1": exp}


def verdict_of(exps: dict[str, Experiment], cid: str) -> str:
    got = next(c for c in evaluate_claims(exps) if c.id == cid)
    want = expected(exps)[cid]
    assert want is not None
    assert got.verdict == want
    return got.verdict


def test_a_true_effect_is_held_and_a_reversed_one_contradicted() -> None:
    rng = np.random.default_rng(0)
    assert verdict_of(e1_run(rng, 0.3, 0.7), "Q1-ood-vla") == HELD
    assert verdict_of(e1_run(rng, 0.7, 0.3), "Q1-ood-vla") == CONTRADICTED


def test_a_null_effect_is_not_resolved_in_at_least_90_percent_of_draws() -> None:
    rng = np.random.default_rng(2)
    got = [verdict_of(e1_run(rng, 0.5, 0.5), "Q1-id-vla") for _ in range(200)]
    assert got.count(NOT_RESOLVED) >= 180, {
        v: got.count(v) for v in set(got)
    }  # 95 % intervals: ~190 expected


def test_small_samples_use_the_bootstrap_and_say_so() -> None:
    exps = e1_run(np.random.default_rng(2), 0.2, 0.9, seeds=6)  # 12 ID pairs: below the normal's 30
    claim = next(c for c in evaluate_claims(exps) if c.id == "Q1-id-vla")
    assert claim.interval.method == "bootstrap"
    assert "paired bootstrap" in claim.evidence
    assert claim.interval.n == 12


def test_length_compares_only_seeds_where_both_succeeded() -> None:
    seeds = tuple(range(80))
    both = [i % 2 == 0 for i in seeds]  # both succeed on even seeds; on odd ones only the VLA does
    vla = Episodes("vla", "nominal", "nominal", "cube_sort", seeds, (True,) * 80, (100,) * 80)
    rft = Episodes(
        "rft", "nominal", "nominal", "cube_sort", seeds, tuple(both), tuple(80 if b else 10 for b in both)
    )
    exps = {"E1": Experiment("E1", "E1", series={"episodes": [vla, rft], "id_conditions": []})}
    claim = next(c for c in evaluate_claims(exps) if c.id == "Q3-length")
    assert claim.interval.n == 40  # the failed RFT episodes' 10 steps never enter
    assert claim.interval.mean == pytest.approx(20.0)
    assert claim.verdict == HELD == expected(exps)["Q3-length"]
