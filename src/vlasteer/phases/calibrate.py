"""``vlasteer calibrate --run DIR``: the conformal steering threshold q̂ on held-out perturbations.

    vlasteer calibrate --run runs/x                          # α = 0.1, the paper's rule
    vlasteer calibrate --run runs/x --calibrate.alpha 0.2 --calibrate.method pac
    vlasteer calibrate --run runs/x --calibrate.per-task     # Mondrian: one q̂ per task

D_cal comes from combinations (visual condition × paraphrase × training task) that neither π^RFT nor ψ
was trained on (``calibrate.conditions`` × ``calibrate.perturbations``). Per combination, N_cal steered
rollouts (π^RFT closed loop) from seeds S + i and N_cal independent base rollouts (task instruction) from
seeds S + 50000 + i give the combination's Δ̂; each steered rollout's o_0 is one calibration example
X = (o_0, task) with s = ψ(X) and that Δ̂, so Y = 1{Δ̂ ≥ 0}. The Calibrator seam
(``calibration.ConformalCalibrator`` with the run's ``calibrate`` config) gives q̂ at α (conformal:
k = ⌈(m + 1)(1 − α)⌉ over the m harmful scores; +inf with a warning when k > m), saved with α, m, k and
every score to ``RUN/threshold.json``; the rows go to ``RUN/datasets/D_cal.json``.

With ``--calibrate.per-task`` (Mondrian) each training task gets its own q̂ from its own rows, and the gate
uses its episode's task's (``thresholds.MondrianThreshold``: threshold.json then holds one threshold per
task, the pooled one for ``--calibrate.fallback pooled``, and which instruction belongs to which task).
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
import time
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.phases.improvement import paired_delta
from vlasteer.phases.improvement import psi
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import stage_config

if TYPE_CHECKING:
    from vlasteer.phases.schema import CalibrateConfig
    from vlasteer.thresholds import AnyThreshold


def run_calibrate(run: RunDir, steered_prefix: str = "calibrate") -> dict:
    """D_cal and q̂ at ``calibrate.alpha``; ``steered_prefix`` names the steered arm's store jobs."""
    from vlasteer.thresholds import MondrianThreshold

    t0 = time.perf_counter()
    c = run.config
    cal = c.calibrate
    combos = list(itertools.product(cal.conditions, cal.perturbations, c.exp.tasks))
    header(
        7,
        "calibrate",
        f"D_cal: {len(combos)} held-out combinations x N_cal={cal.rollouts} (steered + base)",
        rollouts=2 * len(combos) * cal.rollouts,
    )
    per_combo = paired_delta(run, "calibrate", combos, cal.rollouts, "calibrate", steered_prefix)
    rows = d_cal_rows(per_combo)
    specs = [EpisodeSpec(r["task"], r["condition"], r["seed"], r["perturbation"]) for r in rows]
    scores = psi(run, specs)
    for r, s in zip(rows, scores, strict=True):
        r["score"] = float(s)
    threshold, messages = fit_threshold(cal, scores, rows)
    for message in messages:
        print(f"calibrate: warning: {message}", file=sys.stderr)
    if isinstance(threshold, MondrianThreshold):
        threshold = dataclasses.replace(threshold, prompt_groups=prompt_groups(run, threshold.per_group))
        outputs = {
            "per_task": {g: {"q_hat": t.q_hat, "m": t.m, "k": t.k} for g, t in threshold.per_group.items()}
        }
    else:
        outputs = {"q_hat": threshold.q_hat, "m": threshold.m, "k": threshold.k}
    threshold.save(run.threshold_path)
    write_json(run.path("datasets", "D_cal.json"), {"combinations": per_combo, "rows": rows})
    run.mark_finished("calibrate", time.perf_counter() - t0, **outputs)
    if isinstance(threshold, MondrianThreshold):
        print(f"calibrate: {threshold.summary()} -> {run.threshold_path}", file=sys.stderr)
    else:
        print(
            f"calibrate: α={cal.alpha} m={threshold.m} harmful of {threshold.n_cal}, k={threshold.k}, "
            f"q̂={threshold.q_hat:.4f} -> {run.threshold_path}",
            file=sys.stderr,
        )
    return threshold.to_json()


def d_cal_rows(per_combo: Sequence[dict]) -> list[dict]:
    """D_cal rows: one per steered seed of each combination with a Δ̂, labelled with its combination's Δ̂."""
    rows = []
    for combo in per_combo:
        if not np.isfinite(combo["delta_hat"]):
            continue
        for seed in combo["seeds"]:
            rows.append(
                {**{k: combo[k] for k in ("condition", "perturbation", "task", "delta_hat")}, "seed": seed}
            )
    return rows


def fit_threshold(
    cal: CalibrateConfig, scores: np.ndarray, rows: Sequence[dict]
) -> tuple[AnyThreshold, list[str]]:
    """q̂ from ψ ``scores`` (N,) and D_cal ``rows`` (their Δ̂, and their task as the Mondrian group).

    Returns the threshold and the calibrator's warnings (e.g. too few harmful rows), for the stage to print.
    """
    from vlasteer.calibration import ConformalCalibrator
    from vlasteer.thresholds import CalibrationWarning

    deltas = np.array([r["delta_hat"] for r in rows])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        threshold = ConformalCalibrator(cal).fit(scores, deltas, groups=[r["task"] for r in rows])
    return threshold, [str(w.message) for w in caught]


def prompt_groups(run: RunDir, tasks) -> dict[str, str]:
    """Every instruction of each calibrated task (each of the benchmark's perturbations) -> that task.

    The gate sees an episode's instruction, not its task name; this map lets a per-task threshold find the
    task. An instruction two tasks share is left out, so it takes the fallback rather than a wrong task's q̂.
    """
    seen: dict[str, set[str]] = {}
    for task in tasks:
        for pert in run.benchmark.perturbations:
            seen.setdefault(run.instruction(task, pert), set()).add(task)
    return {text: next(iter(owners)) for text, owners in sorted(seen.items()) if len(owners) == 1}


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(argv, "vlasteer calibrate", "Conformal calibration of the improvement head.")
    run_calibrate(open_run(cfg))
    return 0
