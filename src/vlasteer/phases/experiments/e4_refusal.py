"""E4, refusal: NR, RFT and CP success, the confusion matrices, the α sweep and success against FPR.

Test examples are the evaluation episodes of the main combinations: ψ(o_0) of each NR episode's spec,
labelled by its combination's Δ̂ = success(NR) − success(VLA) on the same seeds. The α sweep pools
them with D_cal and splits at random (``vlasteer.calibration.alpha_sweep``); the statistics themselves
live beside the calibration maths in ``vlasteer.calibration``.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np

from vlasteer.methods import label
from vlasteer.phases.experiments.common import Results
from vlasteer.phases.experiments.common import cell
from vlasteer.phases.experiments.common import combos
from vlasteer.phases.experiments.common import episode_records
from vlasteer.phases.improvement import psi
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table


def experiment_e4(run: RunDir, res: Results) -> Experiment | None:
    """Refusal: NR/RFT/CP success, confusion matrices, the α sweep and success against FPR."""
    from vlasteer.calibration import CalibrationWarning
    from vlasteer.calibration import Threshold
    from vlasteer.calibration import alpha_sweep
    from vlasteer.calibration import conformal_threshold
    from vlasteer.calibration import confusion
    from vlasteer.calibration import load_threshold

    e = run.config.evaluate
    if not {"vla", "nr"} <= set(e.methods):
        return None
    main, _ = combos(run)
    threshold = load_threshold(run.threshold_path)
    # one test example per evaluation episode: ψ(o_0) and the combination's Δ̂ = NR − VLA (paired seeds)
    rows = []
    for combo in main:
        nr, vla = res[("nr", *combo)], res[("vla", *combo)]
        pairs = [(a, b) for a, b in zip(nr, vla, strict=True) if a.ok and b.ok]
        if not pairs:
            continue
        delta = float(np.mean([a.success for a, _ in pairs]) - np.mean([b.success for _, b in pairs]))
        for a, b in pairs:
            rows.append(
                {
                    "spec": a.spec,
                    "combo": "/".join(combo),
                    "delta_hat": delta,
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
        cm = confusion(scores, deltas, t).to_dict()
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
    strata = [f"{r['condition']}/{r['perturbation']}/{r['task']}" for r in cal] + [r["combo"] for r in rows]
    sweep = alpha_sweep(all_scores, all_deltas, n_splits=e.sweep_splits, seed=run.config.seed, strata=strata)
    sweep_rows = [s.__dict__ for s in sweep]
    # success against FPR: q̂_α from the whole D_cal, applied to the evaluation episodes; a steered episode
    # is the NR episode and a refused one the VLA episode of the same seed (identical specs and noise)
    curve = []
    for alpha in [s.alpha for s in sweep]:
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
    notes = [
        f"Threshold from `vlasteer calibrate`: α={threshold.alpha}, m={threshold.m} harmful of n={threshold.n_cal}, "
        f"k={threshold.k}, q̂={threshold.q_hat:.4g}.",
        "Confusion: one test example per evaluation episode (ψ of its o_0) labelled by its combination's Δ̂ = "
        "success(NR) − success(VLA) on the same seeds; positive = steering helpful (Δ̂ ≥ 0).",
        f"α sweep: D_cal ∪ evaluation examples, {e.sweep_splits} random calibration/test splits stratified by combination.",
    ]
    if threshold.warning:
        notes.append(f"Calibration warning: {threshold.warning}")
    return Experiment(
        "E4",
        "Refusal: NR, RFT and CP; confusion matrix; α sweep",
        tables=(
            Table("Success rate (all evaluation combinations)", ("method", "success"), success),
            Table("Steering rate (episodes the gate steered)", ("method", "steered"), steer_rate),
            Table(
                "Confusion matrix on evaluation episodes",
                ("gate", "accuracy", "TPR", "FPR", "TNR", "FNR", "refusal rate", "helpful", "harmful"),
                tuple(conf_rows),
            ),
            Table(
                "α sweep: empirical FPR against target α",
                ("alpha", "FPR mean", "FPR s.e.", "TPR mean", "refusal", "splits never steering"),
                tuple(
                    (s.alpha, s.fpr_mean, s.fpr_se, s.tpr_mean, s.refusal_mean, s.never_steers) for s in sweep
                ),
                percent=False,
            ),
        ),
        series={
            "alpha_sweep": sweep_rows,
            "success_vs_fpr": curve,
            "alpha": threshold.alpha,
            "q_hat": threshold.q_hat,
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
