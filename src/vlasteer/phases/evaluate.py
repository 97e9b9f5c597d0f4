"""``vlasteer evaluate --run DIR``: every method on identical seeds, written as experiments E1-E8.

    vlasteer evaluate --run runs/x
    vlasteer evaluate --run runs/x --evaluate.rollouts 50 --evaluate.methods vla sft rft cp

Methods (``evaluate.methods``): ``vla`` (task instruction), ``base`` (the untuned LFP zero-shot, closed
loop), ``sft`` (π^SFT closed loop), ``rft`` (π^RFT gated at ψ ≥ 0), ``cp`` (π^RFT gated at the calibrated
q̂), ``nr`` (π^RFT, never refuses) and ``vla_sft`` (the built-in VLA fine-tuned on D_RFT; a backend that
cannot build it skips it and the experiment notes say so). Every method runs the same episode specs
(seed S + i per combination), so the comparison is paired. Combinations: ``evaluate.conditions`` ×
``evaluate.perturbations`` × training tasks, plus Compose tasks in ``evaluate.compose_condition`` (E2).
ID and OOD are relative to the LFP's training scene (``exp.condition``), as in the paper.

This module wires methods to language sources, plans the episodes and runs them; each experiment
is computed by its own module in ``phases/experiments/`` and written to ``RUN/metrics/<id>.json``
(``vlasteer.results.Experiment``; the series keys are in docs/pipeline.md): E1 success, E2 Compose,
E3 data scaling (when ``evaluate.scaling.sizes`` is set), E4 refusal, E5 the search ablation
(``evaluate.ablation.enabled``), E6 latency (``evaluate.latency.enabled``), E7 successful length, E8 search efficiency.
E1, E2, E4 and E7 are written first, so a later failure keeps them.

No redundant episodes: the gate of π^RFT and π^CP decides once, at o_0, and a refused episode passes
the task instruction to the same VLA from the same initial state and noise, so it is the VLA's
episode of that seed. With ``vla`` and ``nr`` among the methods, the NR episodes' recorded ψ(o_0)
gives each gate's decision; the refused episodes are copied from the VLA's into the gated method's
store job (``meta.reused_from`` names the VLA job) instead of being rerun, and E1 counts them.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from functools import partial
from typing import Any

from vlasteer.environment import EpisodeSpec
from vlasteer.methods import GATED
from vlasteer.phases.experiments.common import combos
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed

VLA_SFT_OPENPI = (
    "VLA-SFT skipped: vla is 'openpi', and only the built-in VLA is fine-tuned in-process. For pi0.5, export "
    "the successful l* rollouts of D_RFT with `vlasteer export-lerobot --store RUN/store --out RUN/lerobot` "
    "(docs/rollouts.md, LeRobot export), fine-tune with openpi's scripts/train.py on that dataset, serve the "
    "result and evaluate it with --evaluate.methods vla --vla-url (docs/libero.md)."
)


def skipped(run: RunDir) -> dict[str, str]:
    """Methods this run's backends cannot build, with the reason E1's notes give (vla_sft with openpi)."""
    return {"vla_sft": VLA_SFT_OPENPI} if run.config.vla == "openpi" else {}


def source_factory(run: RunDir, method: str):
    """The picklable language-source factory of ``method`` (``vlasteer.methods``) in this run."""
    from vlasteer.phases.factories import closed_loop
    from vlasteer.phases.factories import steered
    from vlasteer.phases.sft import ensure_base
    from vlasteer.rollouts.language_sources import TaskInstruction

    d = run.config.device
    if method in ("vla", "vla_sft"):
        return TaskInstruction
    if method == "base":
        return partial(closed_loop, str(ensure_base(run)), d)
    if method == "sft":
        return partial(closed_loop, str(require(run.checkpoint("sft"), "sft")), d)
    rft = str(require(run.checkpoint("rft"), "rft"))
    head = str(require(run.head_path, "fit-head"))
    if method == "rft":
        return partial(steered, rft, head, 0.0, d)
    if method == "cp":
        return partial(steered, rft, head, str(require(run.threshold_path, "calibrate")), d)
    if method == "nr":
        return partial(steered, rft, head, -math.inf, d)
    raise ValueError(method)


def gate_threshold(run: RunDir, method: str):
    """The ``Threshold`` the gate of ``method`` (rft or cp) applies to ψ(o_0)."""
    from vlasteer.thresholds import Threshold
    from vlasteer.thresholds import load_threshold

    if method == "rft":
        return Threshold.fixed(0.0)
    return load_threshold(require(run.threshold_path, "calibrate"))


def plan(run: RunDir) -> list[tuple[str, tuple[str, str, str], int]]:
    """(method, combination, rollouts) of every evaluate job: main combinations, then Compose."""
    e = run.config.evaluate
    main, compose = combos(run)
    skip = skipped(run)
    out = [(m, combo, e.rollouts) for m in e.methods if m not in skip for combo in main]
    out += [(m, combo, e.compose_rollouts) for m in e.compose_methods if m not in skip for combo in compose]
    return out


def job_name(method: str, combo: tuple[str, str, str]) -> str:
    return f"eval/{method}/{'/'.join(combo)}"


def rollouts(run: RunDir, reuse: bool = True) -> tuple[dict[tuple[str, str, str, str], list[Any]], dict]:
    """(method, condition, perturbation, task) -> results for every planned job, and per key the number of
    gate-refused episodes taken from the VLA's (``reuse=False`` reruns them, as the stage did before)."""
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c, e = run.config, run.config.evaluate
    first = stage_seed("evaluate", c.seed, c.seed_block)
    jobs_plan = plan(run)
    rollout = RolloutConfig(progress=False, rng_seed=c.seed)
    # Same seeds across methods, so a framed VLA episode and a framed CP episode of one spec make a
    # side-by-side clip in the report; only the nominal instruction is framed, to keep the store small.
    framed = RolloutConfig(progress=False, rng_seed=c.seed, record_frames=True)
    vlas = {m: run.vla_factory() for m, _, _ in jobs_plan}
    if "vla_sft" in vlas:
        from vlasteer.phases.factories import builtin_vla
        from vlasteer.phases.vla_sft import train_vla_sft

        vlas["vla_sft"] = partial(builtin_vla, str(train_vla_sft(run)))
    jobs = [
        Job(
            name=job_name(m, combo),
            env=run.env_factory(),
            vla=vlas[m],
            source=source_factory(run, m),
            specs=tuple(EpisodeSpec(combo[2], combo[0], first + i, combo[1]) for i in range(n)),
            rollout=framed if m in e.clip_methods and combo[1] == "nominal" else rollout,
            meta={"stage": "evaluate", "method": m},
        )
        for m, combo, n in jobs_plan
    ]
    planned = {(m, combo) for m, combo, _ in jobs_plan}
    # a gated job reuses only where the same combination has VLA and NR episodes (not Compose, without NR)
    gated = [
        k
        for k, (m, combo, _) in enumerate(jobs_plan)
        if reuse and m in GATED and {("vla", combo), ("nr", combo)} <= planned
    ]
    first_pass = [k for k in range(len(jobs)) if k not in set(gated)]
    results: list[list[Any] | None] = [None] * len(jobs)
    for k, rs in zip(first_pass, run.run_jobs([jobs[k] for k in first_pass]), strict=True):
        results[k] = rs
    if gated:
        by_key = {
            (m, *combo): results[k] for k, (m, combo, _) in enumerate(jobs_plan) if results[k] is not None
        }
        for k in gated:
            m, combo, _ = jobs_plan[k]
            _prefill_refused(
                run, jobs[k], gate_threshold(run, m), by_key[("vla", *combo)], by_key[("nr", *combo)]
            )
        run.store.flush()
        for k, rs in zip(gated, run.run_jobs([jobs[k] for k in gated]), strict=True):
            results[k] = rs
    reused = _reused_counts(run, [jobs[k] for k in gated]) if gated else {}
    out = {(m, *combo): rs for (m, combo, _), rs in zip(jobs_plan, results, strict=True)}
    return out, {key: reused.get(job_name(key[0], tuple(key[1:])), 0) for key in out}


def _prefill_refused(run: RunDir, job, threshold, vla: Sequence[Any], nr: Sequence[Any]) -> int:
    """Store the gated ``job``'s refused episodes as copies of the VLA's; returns how many were written.

    The decision is the one the gate makes at o_0: ψ(o_0) is the score the NR episode of the same seed
    recorded (same π^RFT, head and o_0), compared with ``threshold``. Episodes the gate steers, and any
    whose VLA or NR episode errored, are left for the job to run.
    """
    import dataclasses

    from vlasteer.rollouts.store import episode_key
    from vlasteer.thresholds import Threshold

    if type(threshold) is not Threshold:  # a per-task threshold needs the gate's own grouping: run it
        return 0
    vla_by_seed = {r.spec.seed: r for r in vla if r.ok}
    nr_by_seed = {r.spec.seed: r for r in nr if r.ok and r.psi is not None}
    vla_job = job.name.replace(f"eval/{job.meta['method']}/", "eval/vla/", 1)
    written = 0
    for spec in job.specs:
        v, n = vla_by_seed.get(spec.seed), nr_by_seed.get(spec.seed)
        if v is None or n is None or bool(threshold.steer([n.psi])[0]):
            continue
        frames = v.frames
        if job.rollout.record_frames and frames is None:
            try:
                frames = run.store.load_frames(episode_key(vla_job, spec))
            except Exception:  # the VLA episode was stored without frames: the copy has none either
                frames = None
        copy = dataclasses.replace(v, gate=False, psi=float(n.psi), frames=frames)
        if run.store.append(job.name, copy, {**job.meta, "reused_from": vla_job}):
            written += 1
    return written


def _reused_counts(run: RunDir, jobs: Sequence[Any]) -> dict[str, int]:
    """job name -> stored episodes of it that are copies (``meta.reused_from``), this run or an earlier one."""
    import json

    names = {j.name for j in jobs}
    df = run.store.episodes()
    out: dict[str, int] = {}
    for name, meta in zip(df["job"], df["meta"], strict=True):
        if name in names and "reused_from" in json.loads(meta or "{}"):
            out[name] = out.get(name, 0) + 1
    return out


def run_evaluate(run: RunDir) -> dict[str, str]:
    """Run every method on identical seeds and write E1-E8 (those the config turns on) to ``RUN/metrics``."""
    from vlasteer.errors import check_name
    from vlasteer.phases.experiments.e1_success import experiment_e1
    from vlasteer.phases.experiments.e2_compose import experiment_e2
    from vlasteer.phases.experiments.e3_scaling import check_sizes
    from vlasteer.phases.experiments.e3_scaling import experiment_e3
    from vlasteer.phases.experiments.e4_refusal import experiment_e4
    from vlasteer.phases.experiments.e5_ablation import ablation_tasks
    from vlasteer.phases.experiments.e5_ablation import experiment_e5
    from vlasteer.phases.experiments.e6_latency import experiment_e6
    from vlasteer.phases.experiments.e7_length import experiment_e7
    from vlasteer.phases.experiments.e8_search import experiment_e8

    t0 = time.perf_counter()
    e = run.config.evaluate
    main, compose = combos(run)
    skip = skipped(run)
    methods = [m for m in e.methods if m not in skip]
    total = len(methods) * len(main) * e.rollouts + len(e.compose_methods) * len(compose) * e.compose_rollouts
    header(
        8,
        "evaluate",
        f"{len(methods)} methods x {len(main)} combinations x {e.rollouts} + Compose",
        rollouts=total,
    )
    check_sizes(run)  # before any rollout: a size D_RFT cannot supply is a config error
    if e.ablation.enabled:
        ablation_tasks(run)
    if e.latency.enabled:
        check_name("evaluate.latency.perturbation", e.latency.perturbation, run.benchmark.perturbations)
    res, reused = rollouts(run)
    written = {}
    train = {k: v for k, v in res.items() if k[3] in run.config.exp.tasks and k[1:] in set(main)}
    exps = [
        experiment_e1(run, train, methods, skip, reused),
        experiment_e2(run, res, [m for m in e.compose_methods if m not in skip]),
        experiment_e7(run, train, methods),
    ]
    e4 = experiment_e4(run, train)
    if e4 is not None:
        exps.append(e4)
    for x in exps:  # written as they finish, so a later experiment's failure keeps these
        written[x.id] = str(x.save(run.root))
    later = []
    if e.scaling.sizes:
        later.append(experiment_e3)
    if e.ablation.enabled:
        later.append(experiment_e5)
    if e.latency.enabled:
        later.append(experiment_e6)
    later.append(experiment_e8)
    seconds = {"E1,E2,E4,E7": round(time.perf_counter() - t0, 1)}
    for make in later:
        t1 = time.perf_counter()
        x = make(run)
        written[x.id] = str(x.save(run.root))
        seconds[x.id] = round(time.perf_counter() - t1, 1)
    run.mark_finished(
        "evaluate",
        time.perf_counter() - t0,
        experiments=sorted(written),
        experiment_seconds=seconds,
        reused_episodes=int(sum(reused.values())),
    )
    print(f"evaluate: wrote {', '.join(sorted(written))} to {run.path('metrics')}", file=sys.stderr)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(
        argv,
        "vlasteer evaluate",
        "Evaluate every method on identical seeds; write E1-E4, E6-E8 (and E5 with --evaluate.ablation.enabled).",
    )
    run_evaluate(open_run(cfg))
    return 0
