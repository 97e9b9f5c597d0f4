"""``vlasteer calibrate --run DIR``: the conformal steering threshold q̂ on held-out perturbations.

    vlasteer calibrate --run runs/x                          # α = 0.1, the paper's rule
    vlasteer calibrate --run runs/x --calibrate.alpha 0.2 --calibrate.method pac

D_cal comes from combinations (visual condition × paraphrase × training task) that neither π^RFT nor ψ
was trained on (``calibrate.conditions`` × ``calibrate.perturbations``). Per combination, N_cal steered
rollouts (π^RFT closed loop) from seeds S + i and N_cal independent base rollouts (task instruction) from
seeds S + 50000 + i give the combination's Δ̂; each steered rollout's o_0 is one calibration example
X = (o_0, task) with s = ψ(X) and that Δ̂, so Y = 1{Δ̂ ≥ 0}. ``conformal_threshold`` at α gives q̂
(k = ⌈(m + 1)(1 − α)⌉ over the m harmful scores; +inf with a warning when k > m), saved with α, m, k and
every score to ``RUN/threshold.json``; the rows go to ``RUN/datasets/D_cal.json``.
"""

from __future__ import annotations

import itertools
import sys
import time
import warnings
from collections.abc import Sequence
from functools import partial

import numpy as np

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.phases.fit_head import psi
from vlasteer.phases.rundir import BASE_OFFSET
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed


def paired_delta(
    run: RunDir,
    stage: str,
    combos: Sequence[tuple[str, str, str]],
    n: int,
    prefix: str,
    steered_prefix: str | None = None,
) -> list[dict]:
    """Per (condition, perturbation, task): n π^RFT closed-loop rollouts against n independent base rollouts.

    Store jobs are named ``prefix/...``; ``steered_prefix`` (default ``prefix``) names the steered arm's
    alone, so a run with another π^RFT (E5's distilled variants) shares the base rollouts but not these.
    """
    from vlasteer.phases.factories import closed_loop
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import RolloutConfig

    c = run.config
    rft = str(require(run.checkpoint("rft"), "rft"))
    first = stage_seed(stage, c.seed, c.seed_block)
    rollout = RolloutConfig(progress=False, rng_seed=c.seed)
    jobs = []
    for cond, pert, task in combos:
        for arm, source, offset, job_prefix in (
            ("steered", partial(closed_loop, rft, c.device), 0, steered_prefix or prefix),
            ("base", TaskInstruction, BASE_OFFSET, prefix),
        ):
            jobs.append(
                Job(
                    name=f"{job_prefix}/{cond}/{pert}/{task}/{arm}",
                    env=run.env_factory(),
                    vla=run.vla_factory(),
                    source=source,
                    specs=tuple(EpisodeSpec(task, cond, first + offset + i, pert) for i in range(n)),
                    rollout=rollout,
                    meta={"stage": stage, "arm": arm},
                )
            )
    results = run.run_jobs(jobs)
    out = []
    for k, (cond, pert, task) in enumerate(combos):
        steered = [r for r in results[2 * k] if r.ok]
        base = [r for r in results[2 * k + 1] if r.ok]
        p_s = float(np.mean([r.success for r in steered])) if steered else float("nan")
        p_b = float(np.mean([r.success for r in base])) if base else float("nan")
        out.append(
            {
                "condition": cond,
                "perturbation": pert,
                "task": task,
                "steered_success": p_s,
                "base_success": p_b,
                "delta_hat": p_s - p_b,
                "n": len(steered),
                "n_base": len(base),
                "seeds": [int(r.spec.seed) for r in steered],
            }
        )
    return out


def run_calibrate(run: RunDir, steered_prefix: str = "calibrate") -> dict:
    """D_cal and q̂ at ``calibrate.alpha``; ``steered_prefix`` names the steered arm's store jobs."""
    from vlasteer.calibration import CalibrationWarning
    from vlasteer.calibration import conformal_threshold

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
    rows = []
    for combo in per_combo:
        if not np.isfinite(combo["delta_hat"]):
            continue
        for seed in combo["seeds"]:
            rows.append(
                {**{k: combo[k] for k in ("condition", "perturbation", "task", "delta_hat")}, "seed": seed}
            )
    specs = [EpisodeSpec(r["task"], r["condition"], r["seed"], r["perturbation"]) for r in rows]
    scores = psi(run, specs)
    for r, s in zip(rows, scores, strict=True):
        r["score"] = float(s)
    deltas = np.array([r["delta_hat"] for r in rows])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        threshold = conformal_threshold(scores, deltas, cal.alpha, method=cal.method, delta=cal.delta)
    for w in caught:
        print(f"calibrate: warning: {w.message}", file=sys.stderr)
    threshold.save(run.threshold_path)
    write_json(run.path("datasets", "D_cal.json"), {"combinations": per_combo, "rows": rows})
    run.mark_finished(
        "calibrate", time.perf_counter() - t0, q_hat=threshold.q_hat, m=threshold.m, k=threshold.k
    )
    print(
        f"calibrate: α={cal.alpha} m={threshold.m} harmful of {threshold.n_cal}, k={threshold.k}, "
        f"q̂={threshold.q_hat:.4f} -> {run.threshold_path}",
        file=sys.stderr,
    )
    return threshold.to_json()


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(argv, "vlasteer calibrate", "Conformal calibration of the improvement head.")
    run_calibrate(open_run(cfg))
    return 0
