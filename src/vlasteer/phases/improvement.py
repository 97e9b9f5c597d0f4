"""How much steering helps, measured two ways: Δ̂ from paired rollouts and ψ(o_0, task) from the fitted head.

``paired_delta`` runs, per (condition, perturbation, task), n π^RFT closed-loop rollouts against n base
rollouts (task instruction) from the independent seed block S + ``BASE_OFFSET`` + i; calibrate's D_cal
and fit-head's π^RFT labels both use it, so both label with one estimator. ``psi`` scores o_0 of episode
specs with π^RFT's features and the improvement head (calibrate, fit-head and evaluate's E4). These
helpers sit here, not in either stage, so calibrate, fit-head and evaluate import them without a cycle.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.rundir import BASE_OFFSET
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_seed


def instruction(run: RunDir, spec: EpisodeSpec) -> str:
    """The (perturbed) instruction of ``spec`` in the run's benchmark."""
    return run.instruction(spec.task, spec.perturbation)


def rft_features(run: RunDir, specs: Sequence[EpisodeSpec]) -> np.ndarray:
    """(N, d) π^RFT features of o_0 for each spec, told the spec's (perturbed) instruction as the task."""
    from vlasteer.phases.factories import initial_observations
    from vlasteer.phases.factories import lfp

    policy = lfp(str(require(run.checkpoint("rft"), "rft")), run.config.device)
    obs = initial_observations(run.env_factory(), specs)
    return np.asarray(policy.features(obs, [instruction(run, s) for s in specs]), dtype=np.float32)


def psi(run: RunDir, specs: Sequence[EpisodeSpec]) -> np.ndarray:
    """(N,) ψ(o_0, task) of each spec with the fitted head."""
    from vlasteer.phases.factories import head

    if not specs:
        return np.zeros(0)
    return head(str(require(run.head_path, "fit-head"))).predict(rft_features(run, specs))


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
    from vlasteer.rollouts.rollout_config import RolloutConfig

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
        est = delta_hat(results[2 * k], results[2 * k + 1])
        out.append(
            {
                "condition": cond,
                "perturbation": pert,
                "task": task,
                "steered_success": est["steered_success"],
                "base_success": est["base_success"],
                "delta_hat": est["delta_hat"],
                "n": est["n"],
                "n_base": est["n_base"],
                "seeds": [int(r.spec.seed) for r in results[2 * k] if r.ok],
            }
        )
    return out


def delta_hat(steered: Sequence, base: Sequence) -> dict:
    """The one Δ̂ estimator: success rate of the steered rollouts minus that of independent base rollouts.

    Errored rollouts are left out of their arm; an arm with none left gives NaN. D_cal, fit-head's π^RFT
    labels and E4's test labels all use it, with the label Y = 1{Δ̂ ≥ 0} (a tie counts as helpful).
    """
    s = [r for r in steered if r.ok]
    b = [r for r in base if r.ok]
    p_s = float(np.mean([r.success for r in s])) if s else float("nan")
    p_b = float(np.mean([r.success for r in b])) if b else float("nan")
    return {
        "steered_success": p_s,
        "base_success": p_b,
        "delta_hat": p_s - p_b,
        "n": len(s),
        "n_base": len(b),
    }
