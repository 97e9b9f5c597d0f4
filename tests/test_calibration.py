"""Conformal refusal: the paper's quantile, its guarantee, the PAC and per-task options, and metrics."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from vlasteer.calibration import ConformalCalibrator
from vlasteer.calibration import ImprovementGate
from vlasteer.calibration import confusion
from vlasteer.conformal_ranks import binomial_sf
from vlasteer.conformal_ranks import conformal_rank
from vlasteer.conformal_ranks import min_harmful_examples
from vlasteer.conformal_ranks import pac_min_harmful_examples
from vlasteer.conformal_ranks import pac_rank
from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.errors import VlasteerError
from vlasteer.phases.schema import CalibrateConfig
from vlasteer.thresholds import CalibrationWarning
from vlasteer.thresholds import MondrianThreshold
from vlasteer.thresholds import Threshold
from vlasteer.thresholds import conformal_threshold
from vlasteer.thresholds import load_threshold
from vlasteer.thresholds import mondrian_threshold

ALPHAS = (0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40)


def _harmful(scores):
    """Calibration data where every example is harmful (Δ̂ < 0)."""
    return np.asarray(scores, dtype=float), -np.ones(len(scores))


# ---- the quantile, by hand --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("m", "alpha", "k"),
    [
        (9, 0.1, 9),  # (m+1)(1-α) = 9 exactly; naive floats give 9.000000000000002 -> 10
        (19, 0.1, 18),
        (4, 0.2, 4),
        (9, 0.3, 7),  # 10 * 0.7 = 7 exactly; naive floats give 7.000000000000001 -> 8
        (3, 0.25, 3),
        (2, 0.25, 3),  # k > m: never steer
        (99, 0.05, 95),
        (10, 0.1, 10),  # 11 * 0.9 = 9.9 -> 10
        (0, 0.1, 1),
    ],
)
def test_rank_matches_hand_computation(m, alpha, k):
    assert conformal_rank(m, alpha) == k


@pytest.mark.parametrize(("alpha", "need"), [(0.1, 9), (0.05, 19), (0.2, 4), (0.25, 3), (0.3, 3), (0.4, 2)])
def test_min_harmful_examples_is_the_first_m_that_can_steer(alpha, need):
    assert min_harmful_examples(alpha) == need
    assert conformal_rank(need, alpha) <= need
    assert conformal_rank(need - 1, alpha) > need - 1


def test_threshold_is_kth_smallest_harmful_score_and_ignores_helpful_ones():
    harmful = [0.3, 0.1, 0.2, 0.5, 0.4, 0.9, 0.7, 0.8, 0.6]  # m = 9, α = 0.1 -> k = 9 -> max
    helpful = [5.0, -3.0, 2.0]
    s = np.array(harmful + helpful)
    d = np.array([-0.1] * 9 + [0.2, 0.0, 0.5])  # Δ̂ = 0 counts as helpful (Y = 1{Δ̂ ≥ 0})
    t = conformal_threshold(s, d, 0.1)
    assert (t.m, t.k, t.q_hat, t.n_cal) == (9, 9, 0.9, 12)
    assert t.labels == (0,) * 9 + (1, 1, 1)
    assert t.scores == tuple(s)
    # steer iff ψ ≥ q̂: the boundary itself steers
    assert t.steer([0.9, 0.8999, 1.5, -1.0]).tolist() == [True, False, True, False]


def test_threshold_with_ties():
    # sorted harmful scores [0.2, 0.2, 0.5, 0.5, 0.5]; α = 0.4 -> k = ⌈6 · 0.6⌉ = 4 -> 0.5
    s, d = _harmful([0.5, 0.2, 0.5, 0.2, 0.5])
    t = conformal_threshold(s, d, 0.4)
    assert (t.m, t.k, t.q_hat) == (5, 4, 0.5)
    assert t.steer([0.5, 0.49]).tolist() == [True, False]
    # α = 0.5 -> k = 3 -> the first 0.5 of the tied run
    assert conformal_threshold(s, d, 0.5).q_hat == 0.5
    # α = 0.7 -> k = ⌈6 · 0.3⌉ = 2 -> 0.2 (second of the tied pair)
    assert conformal_threshold(s, d, 0.7).q_hat == 0.2


def test_no_harmful_examples_never_steers_and_warns():
    s = np.array([0.1, 0.5, 0.9])
    d = np.array([0.0, 0.3, 0.1])
    with pytest.warns(CalibrationWarning, match=r"at least ⌈1/α⌉ − 1 = 9"):
        t = conformal_threshold(s, d, 0.1)
    assert (t.m, t.k, t.q_hat) == (0, 1, math.inf)
    assert t.never_steers
    assert not t.steer([1e9]).any()
    assert "9" in t.warning


def test_k_above_m_never_steers_and_warns_with_the_needed_count():
    s, d = _harmful(np.linspace(0, 1, 8))  # m = 8 < 9 needed at α = 0.1
    with pytest.warns(CalibrationWarning, match="only 8 harmful"):
        t = conformal_threshold(s, d, 0.1)
    assert t.k == 9
    assert t.q_hat == math.inf
    s, d = _harmful(np.linspace(0, 1, 9))
    with warnings.catch_warnings():
        warnings.simplefilter("error", CalibrationWarning)
        assert conformal_threshold(s, d, 0.1).q_hat == 1.0


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5, float("nan")])
def test_bad_alpha_is_a_config_error(alpha):
    with pytest.raises(ConfigError, match="alpha"):
        conformal_threshold([0.1], [-1.0], alpha)


def test_bad_inputs_name_the_problem():
    with pytest.raises(VlasteerError, match="non-finite"):
        conformal_threshold([0.1, float("nan")], [-1.0, -1.0], 0.1)
    with pytest.raises(VlasteerError, match="one Δ̂ per score"):
        conformal_threshold([0.1, 0.2], [-1.0], 0.1)
    with pytest.raises(UnknownNameError, match="Did you mean"):
        conformal_threshold([0.1], [-1.0], 0.1, method="pack")


# ---- persistence --------------------------------------------------------------------------------


def test_json_round_trip_writes_infinity_explicitly(tmp_path):
    s, d = _harmful([0.1, 0.2])
    with pytest.warns(CalibrationWarning):
        t = conformal_threshold(s, d, 0.1)
    path = t.save(tmp_path / "threshold.json")
    raw = json.loads(path.read_text())
    assert raw["q_hat"] == "inf"
    assert {"alpha", "m", "k", "q_hat", "scores", "labels"} <= raw.keys()
    back = load_threshold(path)
    assert back == t
    assert back.q_hat == math.inf

    s, d = _harmful(np.arange(20) / 10.0)
    t = conformal_threshold(s, d, 0.1)
    assert load_threshold(t.save(tmp_path / "finite.json")) == t
    nr = Threshold.fixed(-math.inf)
    assert load_threshold(nr.save(tmp_path / "nr.json")).steer([-1e9]).all()


def test_loading_garbage_is_a_clear_error(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(VlasteerError, match="not valid JSON"):
        load_threshold(tmp_path / "bad.json")
    with pytest.raises(VlasteerError, match="calibrate"):
        load_threshold(tmp_path / "missing.json")
    with pytest.raises(VlasteerError, match="format"):
        load_threshold({"q_hat": 0.1})


def test_fixed_thresholds_are_the_papers_uncalibrated_variants():
    rft = Threshold.fixed(0.0)  # RFT: steer iff ψ ≥ 0
    assert rft.steer([-0.01, 0.0, 0.3]).tolist() == [False, True, True]
    assert Threshold.fixed(-math.inf).steer([-1e9, 0.0]).all()  # NR never refuses


# ---- agreement with an independent implementation (crepes) ----------------------------------


def test_agrees_with_crepes_class_conditional_p_values():
    """Steer iff crepes' non-smoothed harmful-class p-value is ≤ α (continuous scores).

    crepes' ConformalClassifier, fitted on the harmful calibration scores (non-conformity of a
    point to the "harmful" class = its ψ), gives p = (#{s_i ≥ ψ} + 1)/(m + 1). The paper's rule
    ψ ≥ s⁰_(k) with k = ⌈(m + 1)(1 − α)⌉ is algebraically p ≤ α. Two documented differences:
    crepes' ``predict_set`` keeps a label when p ≥ 1 − confidence, so "harmful excluded from the
    set" is p < α, which refuses where p = α exactly (when (m + 1)α is an integer, e.g. m = 19,
    α = 0.1); and with a test score tied to a calibration score crepes counts the tie against
    steering, while ψ ≥ q̂ counts it for steering. We compare on continuous scores, both ways.
    """
    crepes = pytest.importorskip("crepes")
    rng = np.random.default_rng(0)
    for m in (9, 19, 37, 100):
        cal = rng.normal(size=m)
        test = rng.normal(size=400)
        cc = crepes.ConformalClassifier().fit(cal)
        p = cc.predict_p(test, smoothing=False)
        for alpha in ALPHAS:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", CalibrationWarning)
                t = conformal_threshold(cal, -np.ones(m), alpha)
            ours = t.steer(test)
            assert np.array_equal(ours, p <= alpha + 1e-12), (m, alpha)
            in_set = cc.predict_set(test[:, None], confidence=1 - alpha, smoothing=False)[:, 0].astype(bool)
            boundary = np.isclose(p, alpha)
            assert np.array_equal(ours[~boundary], ~in_set[~boundary]), (m, alpha)
            assert not (~in_set & ~ours).any()  # crepes never steers where we refuse


def test_mondrian_agrees_with_crepes_bins():
    crepes = pytest.importorskip("crepes")
    rng = np.random.default_rng(1)
    tasks = np.array(["a"] * 30 + ["b"] * 50 + ["c"] * 12)
    s = rng.normal(size=tasks.size) + (tasks == "b")
    d = -np.ones(tasks.size)
    test_tasks = rng.choice(["a", "b", "c"], size=300)
    test = rng.normal(size=300)
    p = crepes.ConformalClassifier().fit(s, bins=tasks).predict_p(test, bins=test_tasks, smoothing=False)
    for alpha in (0.1, 0.2, 0.3):
        t = mondrian_threshold(s, d, tasks, alpha)
        assert np.array_equal(t.steer(test, test_tasks), p <= alpha + 1e-12)


# ---- the guarantee, statistically -------------------------------------------------------------


def _exchangeable(rng, n):
    """Latent improvement Δ; the head sees it through noise, Monte Carlo Δ̂ through other noise."""
    true = rng.normal(0.0, 0.2, size=n)
    scores = true + rng.normal(0.0, 0.15, size=n)
    delta_hat = true + rng.normal(0.0, 0.1, size=n)
    return scores, delta_hat


def test_empirical_fpr_stays_at_or_below_alpha():
    """Over many seeded calibration/test draws the mean test FPR is ≤ α (binomial margin), and it
    matches the exact expectation E[(m + 1 − k)/(m + 1)], which catches an off-by-one either way."""
    rng = np.random.default_rng(7)
    reps, n_cal, n_test = 400, 60, 200
    for alpha in ALPHAS:
        fprs, expected = [], []
        for _ in range(reps):
            s, d = _exchangeable(rng, n_cal + n_test)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", CalibrationWarning)
                t = conformal_threshold(s[:n_cal], d[:n_cal], alpha)
            c = confusion(s[n_cal:], d[n_cal:], t)
            fprs.append(c.fpr)
            k_ref = math.ceil(round((t.m + 1) * (1 - alpha), 9))  # independent of conformal_rank
            expected.append(0.0 if k_ref > t.m else (t.m + 1 - k_ref) / (t.m + 1))
        mean = float(np.mean(fprs))
        se = float(np.std(fprs, ddof=1) / math.sqrt(reps))
        assert mean <= alpha + 3 * se, (alpha, mean, se)
        assert abs(mean - float(np.mean(expected))) <= 4 * se, (alpha, mean, np.mean(expected), se)


def test_pac_rank_matches_the_binomial_tail():
    stats = pytest.importorskip("scipy.stats")
    for m in (5, 22, 50, 137):
        for alpha in (0.05, 0.1, 0.3):
            for delta in (0.05, 0.1, 0.5):
                k = pac_rank(m, alpha, delta)
                assert k >= conformal_rank(m, alpha) or delta >= 0.5
                sf = [stats.binom.sf(j - 1, m, 1 - alpha) for j in range(1, m + 1)]
                exact = next((j for j in range(1, m + 1) if sf[j - 1] <= delta), m + 1)
                assert k == exact, (m, alpha, delta)
                assert binomial_sf(k, m, 1 - alpha) == pytest.approx(sf[k - 1] if k <= m else 0.0, abs=1e-12)
    assert pac_min_harmful_examples(0.1, 0.1) == 22  # 0.9^22 = 0.098 ≤ 0.1 < 0.9^21


def test_pac_threshold_holds_with_probability_one_minus_delta():
    """Harmful scores ~ U(0, 1), so a threshold's true FPR is 1 − q̂: count the draws where it exceeds α."""
    rng = np.random.default_rng(3)
    reps, m, alpha, delta = 2000, 80, 0.1, 0.1
    over_pac = over_marginal = 0
    for _ in range(reps):
        s, d = _harmful(rng.random(m))
        pac = conformal_threshold(s, d, alpha, method="pac", delta=delta)
        marginal = conformal_threshold(s, d, alpha)
        assert pac.q_hat >= marginal.q_hat
        over_pac += (1 - pac.q_hat) > alpha
        over_marginal += (1 - marginal.q_hat) > alpha
    margin = 3 * math.sqrt(delta * (1 - delta) / reps)
    assert over_pac / reps <= delta + margin
    assert over_marginal / reps > delta + margin  # why the PAC option exists


# ---- per-task (Mondrian) ------------------------------------------------------------------------


def test_mondrian_thresholds_are_per_task_with_documented_fallbacks():
    rng = np.random.default_rng(5)
    tasks = ["cube"] * 40 + ["mug"] * 40 + ["drawer"] * 3
    s = np.concatenate([rng.normal(0, 1, 40), rng.normal(3, 1, 40), rng.normal(0, 1, 3)])
    d = -np.ones(len(tasks))
    with pytest.warns(CalibrationWarning, match="only 3 harmful"):
        never = mondrian_threshold(s, d, tasks, 0.1)
    for task in ("cube", "mug"):
        mask = np.array(tasks) == task
        assert never.per_group[task].q_hat == conformal_threshold(s[mask], d[mask], 0.1).q_hat
    assert never.per_group["mug"].q_hat > never.per_group["cube"].q_hat
    # a task short of harmful examples, and an unseen task, refuse under "never" ...
    assert never.threshold_for("drawer") == math.inf
    assert never.threshold_for("unseen") == math.inf
    # ... and use the pooled threshold under "pooled"
    with pytest.warns(CalibrationWarning):
        pooled = mondrian_threshold(s, d, tasks, 0.1, fallback="pooled")
    assert pooled.threshold_for("drawer") == pooled.pooled.q_hat == conformal_threshold(s, d, 0.1).q_hat
    assert pooled.threshold_for("cube") == never.threshold_for("cube")
    steer = never.steer([10.0, 10.0, 10.0], ["cube", "mug", "drawer"])
    assert steer.tolist() == [True, True, False]
    with pytest.raises(VlasteerError, match="groups"):
        never.steer([1.0])


def test_mondrian_json_round_trip(tmp_path):
    rng = np.random.default_rng(6)
    tasks = ["a"] * 30 + ["b"] * 30
    s, d = rng.normal(size=60), rng.normal(size=60)
    t = mondrian_threshold(s, d, tasks, 0.2, fallback="pooled")
    back = load_threshold(t.save(tmp_path / "mondrian.json"))
    assert isinstance(back, MondrianThreshold)
    probe = rng.normal(size=50)
    groups = rng.choice(["a", "b", "c"], size=50)
    assert np.array_equal(back.steer(probe, groups), t.steer(probe, groups))


def test_calibrator_seam_follows_its_config():
    rng = np.random.default_rng(8)
    s, d = rng.normal(size=100), rng.normal(size=100)
    t = ConformalCalibrator(CalibrateConfig()).fit(s, d)
    assert isinstance(t, Threshold)
    assert t.alpha == 0.1
    assert t.method == "conformal"
    pac = ConformalCalibrator(CalibrateConfig(method="pac", delta=0.05)).fit(s, d, alpha=0.3)
    assert (pac.method, pac.alpha, pac.delta) == ("pac", 0.3, 0.05)
    per_task = ConformalCalibrator(CalibrateConfig(per_task=True))
    with pytest.raises(ConfigError, match="groups"):
        per_task.fit(s, d)
    assert isinstance(per_task.fit(s, d, groups=["x"] * 100), MondrianThreshold)
    both = ConformalCalibrator(CalibrateConfig(per_task=True, method="pac")).fit(s, d, groups=["x"] * 100)
    assert both.per_group["x"] == conformal_threshold(s, d, 0.1, method="pac")
    with pytest.raises(ConfigError, match="alpha"):
        CalibrateConfig(alpha=1.2)
    with pytest.raises(UnknownNameError):
        CalibrateConfig(fallback="global")


def test_per_task_is_a_flag_of_every_stage_command(tmp_path):
    from vlasteer.phases.rundir import stage_config

    argv = ["--run", str(tmp_path / "r"), "--calibrate.alpha", "0.2", "--calibrate.per-task"]
    config = stage_config([*argv, "--calibrate.fallback", "pooled"], "vlasteer calibrate", "").calibrate
    assert (config.alpha, config.per_task, config.fallback, config.method) == (
        0.2,
        True,
        "pooled",
        "conformal",
    )
    assert not stage_config(argv[:2], "vlasteer calibrate", "").calibrate.per_task  # off by default


def _synthetic_calibration(tmp_path, monkeypatch, **calibrate):
    """``run_calibrate`` on the quick preset with D_cal's rollouts and ψ replaced by fixed synthetic values:
    per (condition, perturbation, task) 12 seeds, Δ̂ < 0 on sood1 and > 0 on sood2, ψ ~ N(task offset, 1)."""
    import dataclasses

    from vlasteer.phases import calibrate as stage
    from vlasteer.phases.presets import PRESETS
    from vlasteer.phases.rundir import RunDir

    q = PRESETS["quick"]
    run = RunDir(
        dataclasses.replace(q, run=tmp_path / "run", calibrate=dataclasses.replace(q.calibrate, **calibrate))
    )
    offsets = {"cube_sort": 0.0, "marker_block": 3.0}  # ψ runs higher on marker_block: one q̂ fits neither

    def paired_delta(run_, name, combos, n, prefix, steered_prefix=None):
        return [
            {
                "condition": c,
                "perturbation": p,
                "task": t,
                "delta_hat": -0.5 if p == "sood1" else 0.25,
                "seeds": list(range(100 * k, 100 * k + 12)),
            }
            for k, (c, p, t) in enumerate(combos)
        ]

    def psi(run_, specs):
        rng = np.random.default_rng(0)
        return np.array([offsets[s.task] + rng.normal() for s in specs])

    monkeypatch.setattr(stage, "paired_delta", paired_delta)
    monkeypatch.setattr(stage, "psi", psi)
    stage.run_calibrate(run)
    rows = json.loads(run.path("datasets", "D_cal.json").read_text())["rows"]
    return run, rows


def test_the_stage_calibrates_through_the_seam_and_its_default_is_the_papers_rule(tmp_path, monkeypatch):
    run, rows = _synthetic_calibration(tmp_path, monkeypatch)
    scores, deltas = [r["score"] for r in rows], [r["delta_hat"] for r in rows]
    saved = json.loads(run.threshold_path.read_text())
    assert saved == conformal_threshold(scores, deltas, 0.25).to_json()  # the same q̂ as before the seam
    assert run.stages()["calibrate"]["q_hat"] == saved["q_hat"]


def test_per_task_calibration_gives_each_task_its_own_threshold_and_the_gate_uses_it(tmp_path, monkeypatch):
    run, rows = _synthetic_calibration(tmp_path, monkeypatch, per_task=True)
    t = load_threshold(run.threshold_path)
    assert isinstance(t, MondrianThreshold)
    for task in ("cube_sort", "marker_block"):
        mine = [r for r in rows if r["task"] == task]
        own = conformal_threshold([r["score"] for r in mine], [r["delta_hat"] for r in mine], 0.25)
        assert t.per_group[task] == own
        assert run.stages()["calibrate"]["per_task"][task]["q_hat"] == own.q_hat
    q_cube, q_marker = t.per_group["cube_sort"].q_hat, t.per_group["marker_block"].q_hat
    assert q_cube < q_marker
    # the gate sees the episode's instruction (any paraphrase, calibrated or not) and applies its task's q̂
    between = (q_cube + q_marker) / 2
    for pert in ("nominal", "sood3"):
        prompts = [run.instruction("cube_sort", pert), run.instruction("marker_block", pert)]
        assert t.steer([between, between], prompts).tolist() == [True, False]
    gate = ImprovementGate(
        features=lambda obs, tasks: np.full((len(tasks), 1), between), head=_SumHead(), threshold=t
    )
    assert gate(None, [run.instruction("cube_sort"), run.instruction("marker_block")]) == [True, False]


class _SumHead:
    """A stand-in improvement head: ψ = sum of the features."""

    def predict(self, features):
        return np.asarray(features, dtype=float).sum(axis=1)


def test_gate_scores_features_and_applies_the_threshold():
    def features(observations, tasks):
        return np.asarray(observations["state"], dtype=np.float32)

    obs = {"state": np.array([[0.5, 0.4], [0.1, 0.0], [-1.0, 0.0]])}
    gate = ImprovementGate(features, _SumHead(), Threshold.fixed(0.0))  # the paper's RFT rule
    assert gate(obs, ["put the cube in the mug"] * 3) == [True, True, False]
    assert gate.last_scores == pytest.approx([0.9, 0.1, -1.0])
    assert ImprovementGate(features, _SumHead(), Threshold.fixed(-math.inf))(obs, ["t"] * 3) == [True] * 3
    # per task: the gate sees prompt text, group_of maps it to the task the threshold was calibrated on
    mondrian = MondrianThreshold(
        per_group={"cube": Threshold.fixed(0.5), "drawer": Threshold.fixed(-5.0)}, pooled=Threshold.fixed(0.0)
    )
    tasks = {"sort the cubes": "cube", "open the drawer": "drawer", "new": "other"}
    gate = ImprovementGate(features, _SumHead(), mondrian, group_of=tasks.__getitem__)
    assert gate(obs, ["sort the cubes", "open the drawer", "new"]) == [True, True, False]
    with pytest.raises(VlasteerError, match=r"\(B, d\)"):
        ImprovementGate(lambda o, t: np.zeros(3), _SumHead(), Threshold.fixed(0.0))(obs, ["a"] * 3)


# ---- metrics ------------------------------------------------------------------------------------


def test_confusion_uses_the_papers_definitions():
    # helpful (Δ̂ ≥ 0): scores 0.9, 0.8, 0.1 ; harmful: 0.7, 0.2, 0.05, 0.0 ; threshold 0.5
    s = [0.9, 0.8, 0.1, 0.7, 0.2, 0.05, 0.0]
    d = [0.2, 0.0, 0.1, -0.3, -0.1, -0.2, -0.5]
    c = confusion(s, d, 0.5)
    assert (c.tp, c.fn, c.fp, c.tn) == (2, 1, 1, 3)
    assert c.tpr == pytest.approx(2 / 3)
    assert c.fnr == pytest.approx(1 / 3)
    assert c.fpr == pytest.approx(1 / 4)
    assert c.tnr == pytest.approx(3 / 4)
    assert c.accuracy == pytest.approx(5 / 7)
    assert c.refusal_rate == pytest.approx(4 / 7)
    assert c.to_dict()["n"] == 7
    assert confusion(s, d, Threshold.fixed(0.5)) == c
    empty = confusion([0.1], [0.2], 0.0)
    assert math.isnan(empty.fpr)
