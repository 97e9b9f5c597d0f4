"""Best-arm allocation on synthetic bandits with known means: bookkeeping, selection, resume."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import VlasteerError
from vlasteer.phases.best_arm import BestArmSearch
from vlasteer.phases.best_arm import load_search
from vlasteer.phases.best_arm import make_search
from vlasteer.phases.best_arm_bounds import kl_bounds
from vlasteer.phases.best_arm_config import BASE
from vlasteer.phases.best_arm_config import METHODS
from vlasteer.phases.best_arm_config import BestArmConfig
from vlasteer.phases.best_arm_config import Pull
from vlasteer.phases.search_efficiency import BanditArgs
from vlasteer.phases.search_efficiency import e8_bandits
from vlasteer.phases.search_efficiency import format_e8
from vlasteer.phases.search_efficiency import methods

CANDIDATES = [f"seq{i:02d}" for i in range(16)]


def _clear_bandit():
    """16 candidates, one clearly best (0.80 against at most 0.55), base VLA at 0.40."""
    means = dict(zip(CANDIDATES, np.linspace(0.15, 0.55, 16), strict=True))
    means["seq07"] = 0.80
    means[BASE] = 0.40
    return means


def _outcome(seed: int, arm: str, index: int, mean: float) -> bool:
    """Rollout ``index`` of ``arm`` is a fixed coin flip: the same rollout gives the same result
    however the search is interrupted, as a seeded environment episode would."""
    digest = hashlib.blake2b(f"{seed}/{arm}/{index}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2**64 < mean


def _run(search: BestArmSearch, means, seed=0, ledger=None, max_tells=None):
    """Drive ``search`` to the end (or for ``max_tells`` tells), recording every executed rollout."""
    tells = 0
    while not search.done:
        for pull in search.ask():
            outcomes = [
                _outcome(seed, pull.arm, i, means[pull.arm])
                for i in range(pull.first, pull.first + pull.count)
            ]
            if ledger is not None:
                ledger.extend((pull.arm, i) for i in range(pull.first, pull.first + pull.count))
            search.tell(pull.arm, outcomes)
            tells += 1
            if max_tells is not None and tells >= max_tells:
                return search
    return search


# ---- successive halving: the paper's schedule ---------------------------------------------------


def test_successive_halving_spends_exactly_the_configured_budget():
    means = _clear_bandit()
    config = BestArmConfig()  # M = 25, G = 8, 75 more, 100 base
    search = make_search(config, CANDIDATES)
    first = search.ask()
    assert sorted(p.arm for p in first) == sorted([BASE, *CANDIDATES])
    assert all(p.first == 0 for p in first)
    assert {p.arm: p.count for p in first}[BASE] == 100
    assert all(p.count == 25 for p in first if p.arm != BASE)
    _run(search, means)
    assert search.done
    assert search.ask() == []
    pulls = {e.arm: e.pulls for e in search.estimates()}
    assert sorted(pulls.values()) == [25] * 8 + [100] * 8
    assert search.spent == 16 * 25 + 8 * 75 == search.budget == config.sh_budget(16)
    assert search.pulls[BASE] == 100
    # the survivors are the top 8 by their first-round mean
    first_round = {c: sum(_outcome(0, c, i, means[c]) for i in range(25)) for c in CANDIDATES}
    survivors = {c for c, n in pulls.items() if n == 100}
    assert min(first_round[c] for c in survivors) >= max(first_round[c] for c in set(CANDIDATES) - survivors)
    assert search.best in survivors


def test_successive_halving_finds_the_true_best_with_high_probability():
    means = _clear_bandit()
    hits = [
        _run(make_search(BestArmConfig(seed=s), CANDIDATES), means, seed=s).best == "seq07" for s in range(40)
    ]
    assert np.mean(hits) >= 0.95


def test_fewer_candidates_than_kept_all_get_the_full_schedule():
    means = {"a": 0.2, "b": 0.7, "c": 0.5, BASE: 0.4}
    search = _run(make_search(BestArmConfig(), ["a", "b", "c"]), means)
    assert [e.pulls for e in search.estimates()] == [100, 100, 100]
    assert search.spent == search.budget == 300


def test_configurable_schedule_and_single_round():
    means = _clear_bandit()
    config = BestArmConfig(initial_rollouts=10, keep_top=3, extra_rollouts=0, base_rollouts=7)
    search = _run(make_search(config, CANDIDATES), means)
    assert search.spent == 160
    assert search.pulls[BASE] == 7
    assert len(search.alive) == 3


def test_delta_hat_and_standard_error():
    search = make_search(
        BestArmConfig(initial_rollouts=4, keep_top=1, extra_rollouts=0, base_rollouts=5), ["x", "y"]
    )
    search.ask()
    search.tell(BASE, [1, 0, 0, 0, 1])
    search.tell("x", [True, True, True, False])
    search.tell("y", 1, n=4)
    x, y = search.estimates()
    assert (x.pulls, x.successes, x.mean) == (4, 3, 0.75)
    assert x.delta_hat == pytest.approx(0.75 - 0.4)
    assert x.se == pytest.approx(math.sqrt(0.75 * 0.25 / 4))
    assert x.delta_se == pytest.approx(math.sqrt(0.75 * 0.25 / 4 + 0.4 * 0.6 / 5))
    assert y.delta_hat == pytest.approx(0.25 - 0.4)
    assert search.done
    assert search.best == "x"
    summary = search.summary()
    assert summary["best"] == "x"
    assert summary["best_delta_hat"] == pytest.approx(0.35)
    assert summary["alive"] == 1


# ---- the adaptive methods ----------------------------------------------------------------------


@pytest.mark.parametrize("method", ["lucb", "elimination"])
def test_adaptive_methods_find_the_true_best_on_half_the_budget(method):
    means = _clear_bandit()
    sh_budget = BestArmConfig().sh_budget(16)
    runs = [
        _run(make_search(BestArmConfig(method=method, seed=s), CANDIDATES), means, seed=s) for s in range(20)
    ]
    assert np.mean([r.best == "seq07" for r in runs]) >= 0.9
    assert all(r.spent <= r.budget <= sh_budget // 2 for r in runs)
    assert all(r.pulls[BASE] == 100 for r in runs)
    if method == "lucb":  # LUCB certifies a clear winner before its budget runs out
        assert all(r.best == "seq07" for r in runs)
        assert np.mean([r.spent for r in runs]) < 0.95 * runs[0].budget


def test_lucb_spends_most_on_the_contenders():
    means = _clear_bandit()
    search = _run(make_search(BestArmConfig(method="lucb"), CANDIDATES), means)
    pulls = {e.arm: e.pulls for e in search.estimates()}
    assert pulls["seq07"] == max(pulls.values())
    assert pulls["seq00"] == search.config.warmup_rollouts  # the worst arm never leaves warm-up


def test_lucb_with_more_challengers_pulls_more_arms_per_round():
    means = _clear_bandit()
    search = make_search(BestArmConfig(method="lucb", challengers=3), CANDIDATES)
    first = search.ask()  # warm-up: everyone
    for pull in first:
        search.tell(pull.arm, [_outcome(0, pull.arm, i, means[pull.arm]) for i in range(pull.count)])
    round_ = search.ask()
    assert len(round_) == 4
    assert all(p.count == 5 for p in round_)
    assert search.best in {p.arm for p in round_}
    _run(search, means)
    assert search.best == "seq07"


def test_elimination_drops_clearly_worse_arms():
    means = _clear_bandit()
    search = _run(make_search(BestArmConfig(method="elimination"), CANDIDATES), means)
    assert "seq07" in search.alive
    assert "seq00" not in search.alive
    assert search.estimate("seq00").alive is False


def test_adaptive_budget_is_respected_even_without_separation():
    means = dict.fromkeys(CANDIDATES, 0.5)
    means[BASE] = 0.5
    for method in ("lucb", "elimination"):
        search = _run(make_search(BestArmConfig(method=method, budget=333), CANDIDATES), means)
        assert search.done
        assert search.spent <= 333
        assert search.spent >= 333 - 16 * search.config.batch_rollouts  # leftovers smaller than one round


def test_kl_bounds_contain_the_mean_and_shrink():
    lo, hi = kl_bounds(np.array([5, 50, 0, 10]), np.array([10, 100, 10, 10]), beta=2.0)
    assert np.all(lo <= np.array([0.5, 0.5, 0.0, 1.0]))
    assert np.all(hi >= np.array([0.5, 0.5, 0.0, 1.0]))
    assert hi[1] - lo[1] < hi[0] - lo[0]
    assert lo[2] == 0.0
    assert 0.0 < hi[2] < 1.0
    assert hi[3] == pytest.approx(1.0)
    # 10 · kl(0.5, hi) = β at the bound
    p, q = 0.5, hi[0]
    assert 10 * (p * math.log(p / q) + (1 - p) * math.log((1 - p) / (1 - q))) == pytest.approx(2.0, abs=1e-6)


# ---- the protocol: idempotent asks, no duplicate rollouts, resume ---------------------------------


def test_ask_is_idempotent_and_partial_tells_advance_the_rollout_index():
    search = make_search(BestArmConfig(), CANDIDATES)
    assert search.ask() == search.ask()
    search.tell("seq03", [1, 0, 1])
    owed = {p.arm: p for p in search.ask()}
    assert owed["seq03"] == Pull("seq03", 3, 22)
    assert owed["seq04"] == Pull("seq04", 0, 25)


def test_telling_more_than_owed_or_an_unknown_arm_is_refused():
    search = make_search(BestArmConfig(), CANDIDATES)
    with pytest.raises(VlasteerError, match="duplicate"):
        search.tell("seq01", [1])  # nothing asked yet
    search.ask()
    with pytest.raises(VlasteerError, match="duplicate"):
        search.tell("seq01", [1] * 26)
    with pytest.raises(UnknownNameError, match="Did you mean 'seq01'"):
        search.tell("seq01x", [1])
    with pytest.raises(VlasteerError, match="True/1"):
        search.tell("seq01", [2])
    with pytest.raises(VlasteerError, match="True/1"):
        search.tell("seq01", [0.5])


def test_a_rollout_that_keeps_failing_can_be_skipped_for_a_fresh_index():
    search = make_search(
        BestArmConfig(initial_rollouts=3, keep_top=1, extra_rollouts=0, base_rollouts=0), ["a"]
    )
    assert search.ask() == [Pull("a", 0, 3)]
    search.tell("a", [1])
    search.skip("a")  # rollout 1 crashes the simulator every time
    assert search.ask() == [Pull("a", 2, 2)]  # still 2 owed, from index 2 on
    search.tell("a", [0, 1])
    assert search.done
    assert search.estimate("a").pulls == 3
    assert BestArmSearch.from_state_dict(search.state_dict()).skipped == {"a": 1}
    with pytest.raises(VlasteerError, match="owed"):
        search.skip("a")


@pytest.mark.parametrize("method", METHODS)
def test_resume_mid_search_gives_the_same_answer_with_no_duplicate_rollouts(method, tmp_path):
    means = _clear_bandit()
    config = BestArmConfig(method=method, seed=3)
    reference = _run(make_search(config, CANDIDATES), means, seed=5)

    ledger: list[tuple[str, int]] = []
    search = make_search(config, CANDIDATES)
    rng = np.random.default_rng(0)
    path = tmp_path / "search.json"
    kills = 0
    while not search.done:
        # run a random number of tells, sometimes splitting a pull, then "kill" and resume from disk
        budget = int(rng.integers(1, 12))
        for pull in search.ask()[:budget]:
            cut = int(rng.integers(1, pull.count + 1))
            idx = range(pull.first, pull.first + cut)
            ledger.extend((pull.arm, i) for i in idx)
            search.tell(pull.arm, [_outcome(5, pull.arm, i, means[pull.arm]) for i in idx])
        search.save(path)
        search = load_search(path)
        kills += 1
    assert kills > 3
    assert len(ledger) == len(set(ledger))  # no rollout ran twice
    assert search.best == reference.best
    assert search.pulls == reference.pulls
    assert search.successes == reference.successes
    assert search.spent + search.pulls[BASE] == len(ledger)
    assert json.loads(path.read_text())["config"]["method"] == method


def test_state_round_trip_is_exact():
    search = _run(make_search(BestArmConfig(method="lucb"), CANDIDATES), _clear_bandit(), max_tells=30)
    back = BestArmSearch.from_state_dict(json.loads(json.dumps(search.state_dict())))
    assert type(back) is type(search)
    assert back.state_dict() == search.state_dict()
    assert back.ask() == search.ask()


def test_bad_configs_and_candidates_name_the_problem(tmp_path):
    with pytest.raises(ConfigError, match="keep_top"):
        BestArmConfig(keep_top=0)
    with pytest.raises(ConfigError, match="delta"):
        BestArmConfig(delta=1.0)
    with pytest.raises(UnknownNameError, match="Did you mean 'lucb'"):
        BestArmConfig(method="lcub")
    with pytest.raises(VlasteerError, match="unique"):
        make_search(BestArmConfig(), ["a", "a"])
    with pytest.raises(VlasteerError, match="reserved"):
        make_search(BestArmConfig(), [BASE])
    with pytest.raises(VlasteerError, match="at least one"):
        make_search(BestArmConfig(), [])
    with pytest.raises(VlasteerError, match="new search"):
        load_search(tmp_path / "none.json")


def test_config_is_a_cli():
    from vlasteer.config import parse

    config = parse(BestArmConfig, ["--method", "lucb", "--budget", "300"], prog="search", description="")
    assert (config.method, config.budget, config.initial_rollouts) == ("lucb", 300, 25)


def test_e8_benchmark_compares_every_method_on_each_scenario():
    rows, verdicts = e8_bandits(BanditArgs(reps=2, scenarios=("clear",)))
    assert {r["method"] for r in rows} == set(methods())
    assert {r["scenario"] for r in rows} == {"clear"}
    assert all(0.0 <= r["hit"] <= 1.0 and r["spent"] > 0 for r in rows)
    assert set(verdicts) == {"clear"}
    assert isinstance(verdicts["clear"]["met"], bool)
    assert "P(best)" in format_e8(rows, verdicts)
