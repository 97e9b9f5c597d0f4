"""E4, refusal: NR, RFT and CP success, the confusion matrices, the grouped α sweep, leave-one-condition-out
FPR and success against FPR.

Test examples are the evaluation episodes of the main combinations: ψ(o_0) of each NR episode's spec,
labelled by its combination's Δ̂ from the same estimator as D_cal (``phases.improvement.delta_hat``):
the NR episodes (π^RFT closed loop, never refusing) against ``evaluate.rollouts`` base episodes (task
instruction) on the independent base seeds S + ``BASE_OFFSET`` + i, with Y = 1{Δ̂ ≥ 0} in both.
Calibration statistics treat the combination as the unit (``vlasteer.stats.calibration``): the α
sweep splits D_cal ∪ test by combination, the leave-one-condition-out FPR calibrates on every other
condition, and the effective m counts harmful combinations.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.methods import label
from vlasteer.phases.experiments.common import Results
from vlasteer.phases.experiments.common import cell
from vlasteer.phases.experiments.common import combos
from vlasteer.phases.experiments.common import episode_records
from vlasteer.phases.improvement import delta_hat
from vlasteer.phases.improvement import psi
from vlasteer.phases.rundir import BASE_OFFSET
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_seed
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table


def experiment_e4(run: RunDir, res: Results) -> Experiment | None:
    """Refusal: NR/RFT/CP success, confusion matrices, the α sweep and success against FPR."""
    from vlasteer.calibration import confusion
    from vlasteer.stats.calibration import ALPHAS
    from vlasteer.stats.calibration import grouped_alpha_sweep
    from vlasteer.stats.calibration import harmful_count
    from vlasteer.stats.calibration import leave_one_condition_out
    from vlasteer.thresholds import CalibrationWarning
    from vlasteer.thresholds import Threshold
    from vlasteer.thresholds import conformal_threshold
    from vlasteer.thresholds import load_threshold

    e = run.config.evaluate
    if not {"vla", "nr"} <= set(e.methods):
        return None
    main, _ = combos(run)
    threshold = load_threshold(run.threshold_path)
    base = base_rollouts(run, main)
    # one test example per NR episode: ψ(o_0) and its combination's Δ̂ (NR against independent base seeds)
    rows = []
    for combo in main:
        nr, vla = res[("nr", *combo)], res[("vla", *combo)]
        est = delta_hat(nr, base[combo])
        if not math.isfinite(est["delta_hat"]):
            continue
        for a, b in zip(nr, vla, strict=True):
            if a.ok and b.ok:
                rows.append(
                    {
                        "spec": a.spec,
                        "combo": "/".join(combo),
                        "condition": combo[0],
                        "delta_hat": est["delta_hat"],
                        "nr_success": bool(a.success),
                        "vla_success": bool(b.success),
                    }
                )
    scores = psi(run, [r["spec"] for r in rows])
    deltas = np.array([r["delta_hat"] for r in rows])
    methods = [m for m in ("nr", "rft", "cp") if m in e.methods]
    success = tuple((label(m), cell([r for combo in main for r in res[(m, *combo)]])) for m in methods)
    steer_rate = tuple(
        (
            label(m),
            Cell.success_rate(
                sum(bool(r.gate) for combo in main for r in res[(m, *combo)] if r.ok),
                sum(r.ok for combo in main for r in res[(m, *combo)]),
            ),
        )
        for m in methods
    )
    thresholds = {"NR": Threshold.fixed(-math.inf), "RFT": Threshold.fixed(0.0), "CP": threshold}
    conf_rows, conf_series = [], {}
    for name, t in thresholds.items():
        # a per-task (Mondrian) threshold decides each example with its task's q̂
        cm = confusion(scores, deltas, t, groups=[r["spec"].task for r in rows]).to_dict()
        conf_series[name] = cm
        conf_rows.append(
            (
                name,
                *[cm[k] for k in ("accuracy", "tpr", "fpr", "tnr", "fnr", "refusal_rate")],
                cm["n_helpful"],
                cm["n_harmful"],
            )
        )
    cal = json.loads(require(run.path("datasets", "D_cal.json"), "calibrate").read_text())["rows"]
    cal_scores = np.array([r["score"] for r in cal])
    cal_deltas = np.array([r["delta_hat"] for r in cal])
    all_scores = np.concatenate([cal_scores, scores])
    all_deltas = np.concatenate([cal_deltas, deltas])
    groups = [f"{r['condition']}/{r['perturbation']}/{r['task']}" for r in cal] + [r["combo"] for r in rows]
    conditions = [r["condition"] for r in cal] + [r["condition"] for r in rows]
    # a split by combination needs two combinations; a smaller run (one LIBERO smoke episode) has no sweep
    sweep = (
        grouped_alpha_sweep(all_scores, all_deltas, groups, n_splits=e.sweep_splits, seed=run.config.seed)
        if len(set(groups)) >= 2
        else []
    )
    sweep_rows = [dataclasses.asdict(s) for s in sweep]
    held_out = (
        leave_one_condition_out(all_scores, all_deltas, conditions, threshold.alpha, groups=groups)
        if len(set(conditions)) >= 2
        else []
    )
    counts = {
        "D_cal": harmful_count(cal_deltas, groups[: len(cal)]),
        "test": harmful_count(deltas, groups[len(cal) :]),
    }
    # success against FPR: q̂_α from the whole D_cal, applied to the evaluation episodes; a steered episode
    # is the NR episode and a refused one the VLA episode of the same seed (identical specs and noise)
    curve = []
    for alpha in ALPHAS:  # the sweep's levels
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CalibrationWarning)
            t = conformal_threshold(cal_scores, cal_deltas, alpha)
        steer = t.steer(scores)
        succ = [r["nr_success"] if s else r["vla_success"] for r, s in zip(rows, steer, strict=True)]
        cm = confusion(scores, deltas, t)
        curve.append(
            {
                "alpha": alpha,
                "q_hat": t.q_hat,
                "fpr": cm.fpr,
                "tpr": cm.tpr,
                "refusal_rate": cm.refusal_rate,
                "success": float(np.mean(succ)) if succ else math.nan,
                "n": len(succ),
            }
        )
    if rows:
        curve.append(
            {
                "alpha": None,
                "label": "NR",
                "fpr": confusion(scores, deltas, -math.inf).fpr,
                "success": float(np.mean([r["nr_success"] for r in rows])),
                "n": len(rows),
            }
        )
        curve.append(
            {
                "alpha": None,
                "label": "VLA",
                "fpr": 0.0,
                "success": float(np.mean([r["vla_success"] for r in rows])),
                "n": len(rows),
            }
        )
    cal_n = run.config.calibrate.rollouts
    notes = [
        f"Threshold from `vlasteer calibrate`: {threshold.summary()} "
        f"(effective m = {counts['D_cal'].m_eff} harmful of {counts['D_cal'].n_groups} combinations).",
        "One Δ̂ estimator for D_cal and the test labels: success of π^RFT closed loop minus success of the task "
        f"instruction on independent base seeds; D_cal: {cal_n} steered + {cal_n} base rollouts per combination; "
        f"test: the {e.rollouts} NR episodes + {e.rollouts} base rollouts per evaluation combination. Both label "
        "Y = 1{Δ̂ ≥ 0}: a tie counts as helpful in both.",
        f"Confusion: one test example per evaluation episode (ψ of its o_0); {counts['test'].m} harmful of "
        f"{counts['test'].n} examples, from {counts['test'].m_eff} harmful of {counts['test'].n_groups} combinations "
        "(the effective m).",
        f"α sweep: D_cal ∪ evaluation examples, {e.sweep_splits} random splits by combination (a combination's rows "
        "are all on one side); margin = the one-sided 95 % binomial margin of an FPR over the harmful combinations "
        "(vlasteer.stats.calibration).",
        "Leave one condition out: q̂ at α from the other conditions' rows, tested on the held-out condition's "
        "rows (transfer to a condition the calibration never saw).",
    ]
    h = run.config.head
    if h.ensemble > 1:
        notes.append(
            f"Beyond the paper: ψ is an ensemble of {h.ensemble} heads (seeds {h.seed}…{h.seed + h.ensemble - 1}), "
            f"scored mean − {h.ensemble_spread:g} × sd of their predictions, so it falls where they disagree; "
            'q̂ is calibrated on that score (docs/lfp.md, "How stable is the gate?").'
        )
    if threshold.warning:
        notes.append(f"Calibration warning: {threshold.warning}")
    return Experiment(
        "E4",
        "Refusal: NR, RFT and CP; confusion matrix; α sweep",
        tables=tuple(
            t
            for t in (
                Table("Success rate (all evaluation combinations)", ("method", "success"), success),
                Table("Steering rate (episodes the gate steered)", ("method", "steered"), steer_rate),
                Table(
                    "Confusion matrix on evaluation episodes",
                    ("gate", "accuracy", "TPR", "FPR", "TNR", "FNR", "refusal rate", "helpful", "harmful"),
                    tuple(conf_rows),
                ),
                Table(
                    "α sweep by combination: empirical FPR against target α",
                    (
                        "alpha",
                        "FPR mean",
                        "FPR sd",
                        "margin",
                        "TPR mean",
                        "refusal",
                        "harmful test combos",
                        "never steers",
                    ),
                    tuple(
                        (
                            s.alpha,
                            s.fpr_mean,
                            s.fpr_sd,
                            s.fpr_margin,
                            s.tpr_mean,
                            s.refusal_mean,
                            s.m_test_groups,
                            s.never_steers,
                        )
                        for s in sweep
                    ),
                    percent=False,
                ),
                Table(
                    f"Leave one condition out at α = {threshold.alpha:g}: calibrated on the others, tested on it",
                    (
                        "held-out condition",
                        "q̂",
                        "FPR",
                        "margin",
                        "TPR",
                        "refusal",
                        "harmful combos",
                        "examples",
                    ),
                    tuple(
                        (
                            h.condition,
                            h.q_hat,
                            h.fpr,
                            h.fpr_margin,
                            h.tpr,
                            h.refusal_rate,
                            h.m_test_groups,
                            h.n_test,
                        )
                        for h in held_out
                    ),
                    percent=False,
                ),
            )
            if t.rows  # a run with one combination or one condition has no sweep or hold-out rows
        ),
        series={
            "alpha_sweep": sweep_rows,
            "leave_one_condition_out": [dataclasses.asdict(h) for h in held_out],
            "harmful": {k: dataclasses.asdict(v) for k, v in counts.items()},
            "success_vs_fpr": curve,
            "alpha": threshold.alpha,
            "q_hat": getattr(threshold, "q_hat", None),  # a per-task threshold has one per task
            "confusion": conf_series,
            "success": dict(success),
            "fpr": {name: cm["fpr"] for name, cm in conf_series.items()},
            "episodes": episode_records(
                {(m, *combo): res[(m, *combo)] for m in ("vla", *methods) for combo in main}
            ),
            "test_examples": [
                {"combo": r["combo"], "score": float(s), "delta_hat": r["delta_hat"]}
                for r, s in zip(rows, scores, strict=True)
            ],
        },
        notes=tuple(notes),
    )


def base_rollouts(run: RunDir, main) -> dict[tuple[str, str, str], list]:
    """``evaluate.rollouts`` base rollouts (task instruction) per main combination on the independent base
    seeds, the base arm of E4's Δ̂ (stored as ``eval/e4_base/...``)."""
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c, e = run.config, run.config.evaluate
    first = stage_seed("evaluate", c.seed, c.seed_block) + BASE_OFFSET
    jobs = [
        Job(
            name=f"eval/e4_base/{'/'.join(combo)}",
            env=run.env_factory(),
            vla=run.vla_factory(),
            source=TaskInstruction,
            specs=tuple(EpisodeSpec(combo[2], combo[0], first + i, combo[1]) for i in range(e.rollouts)),
            rollout=RolloutConfig(progress=False, rng_seed=c.seed),
            meta={"stage": "evaluate", "method": "vla", "arm": "base"},
        )
        for combo in main
    ]
    return dict(zip(main, run.run_jobs(jobs), strict=True))
