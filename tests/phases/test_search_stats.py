"""Search's statistics on a hand-driven best-arm state: ℓ*, Δ̂ ± s.e., results.json entries and D_Δ rows."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.best_arm import make_search
from vlasteer.phases.best_arm_config import BASE
from vlasteer.phases.best_arm_config import BestArmConfig
from vlasteer.phases.search import choose_seed_rollout
from vlasteer.phases.search import d_delta_rows
from vlasteer.phases.search import search_entry

CANDIDATES = {
    "seed": ["pick the cube", "pick the cube", "place it"],
    "cand00": ["grab the cube", "put it in the bin", "put it in the bin"],
    "cand01": ["take the cube", "drop it"],
}
# per arm, the outcome of rollout index i; index 4 of cand00 fails for good and is skipped
OUTCOMES = {
    BASE: [1, 0, 0, 0],
    "seed": [1, 0, 0, 0],
    "cand00": [1, 1, 1, 0, None, 1, 0],
    "cand01": [1, 1, 0, 0, 0, 0],
}


def finished_search():
    """Successive halving (M=4, G=2, +2), driven the way ``run_search`` drives it: rollout-index order."""
    config = BestArmConfig(initial_rollouts=4, keep_top=2, extra_rollouts=2, base_rollouts=4)
    search = make_search(config, list(CANDIDATES))
    for _ in range(10):
        pulls = search.ask()
        if not pulls:
            break
        for pull in pulls:
            for i in range(pull.first, pull.first + pull.count):
                outcome = OUTCOMES[pull.arm][i]
                if outcome is None:
                    search.skip(pull.arm)
                else:
                    search.tell(pull.arm, [bool(outcome)])
    assert search.done
    return search


def test_best_arm_is_the_highest_mean_survivor_and_its_delta_is_against_the_base_arm():
    search = finished_search()
    entry = search_entry("cube_sort", "nominal/sood1", ["pick the cube"], CANDIDATES, search)
    # cand00: 4 of 6 told rollouts succeeded (index 4 skipped); base: 1 of 4
    p, n, pb, nb = 4 / 6, 6, 1 / 4, 4
    assert entry["best"] == "cand00"
    assert entry["best_sequence"] == CANDIDATES["cand00"]
    assert entry["delta_hat"] == pytest.approx(p - pb)
    assert entry["delta_se"] == pytest.approx(math.sqrt(p * (1 - p) / n + pb * (1 - pb) / nb))
    assert entry["base"] == {"pulls": 4, "successes": 1}
    assert entry["spent"] == 4 + 6 + 6  # seed's first round, cand00 and cand01 with their extra rollouts
    by_id = {c["id"]: c for c in entry["candidates"]}
    assert [c["id"] for c in entry["candidates"]] == list(CANDIDATES)
    assert by_id["seed"]["delta_hat"] == pytest.approx(0.0)
    assert by_id["seed"]["alive"] is False  # halved away after the first round
    assert by_id["cand01"]["success"] == pytest.approx(2 / 6)
    assert by_id["cand01"]["success_se"] == pytest.approx(math.sqrt((2 / 6) * (4 / 6) / 6))
    # a reader sees each distinct phrase of a sequence once, in order
    assert by_id["cand00"]["sequence_head"] == ["grab the cube", "put it in the bin"]
    assert by_id["seed"]["sequence_head"] == ["pick the cube", "place it"]


def test_d_delta_has_one_row_per_rollout_index_of_l_star_labelled_with_its_delta():
    search = finished_search()
    rows = d_delta_rows("cube_sort", "nominal/sood1", search, base_seed=1000)
    # ℓ* was given rollout indices 0..6 (6 told, index 4 skipped): o_0 of each is a row
    assert [r["seed"] for r in rows] == list(range(1000, 1007))
    p, pb = 4 / 6, 1 / 4
    for r in rows:
        assert (r["task"], r["condition"], r["perturbation"], r["context"]) == (
            "cube_sort",
            "nominal",
            "sood1",
            "nominal/sood1",
        )
        assert r["delta_hat"] == pytest.approx(p - pb)
        assert r["delta_se"] == pytest.approx(math.sqrt(p * (1 - p) / 6 + pb * (1 - pb) / 4))


def _rollout(seed: int, success: bool, ok: bool = True, prompts=("p",)):
    return SimpleNamespace(
        spec=EpisodeSpec("t", "nominal", seed, "nominal"), success=success, ok=ok, prompts=list(prompts)
    )


def test_seed_rollout_is_the_first_success_by_seed_else_the_first_that_ran():
    a, b, c = _rollout(7, False), _rollout(5, True), _rollout(3, True, ok=False)
    assert choose_seed_rollout([a, b, c]) is b  # c has the lowest seed but errored, so it does not count
    d = _rollout(4, True)
    assert choose_seed_rollout([a, b, d]) is d  # the lowest successful seed, whatever the order given
    e, f = _rollout(9, False), _rollout(2, False)
    assert choose_seed_rollout([e, f]) is f  # none succeeded: the lowest seed that ran
    assert choose_seed_rollout([c, _rollout(1, True, prompts=())]) is None  # errored or no prompts: none ran
