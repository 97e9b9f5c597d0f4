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

Written to ``RUN/metrics/`` (``vlasteer.results.Experiment``; the series keys are in docs/pipeline.md):
E1 success by condition, perturbation and task; E2 Compose; E3 data scaling (``phases/scaling.py``, when
``evaluate.scaling_sizes`` is set); E4 refusal (NR/RFT/CP success, confusion matrices, the α sweep over
random calibration/test splits, success against FPR); E5 the search ablation (``evaluate.ablation``;
each variant distilled into its own calibrated policy with ``evaluate.ablation_distilled``,
``phases/ablation.py``); E6
latency of the VLA alone and steered by the run's π^RFT, sync and async (``vlasteer.deploy.latency``,
``evaluate.latency``); E7 mean length of successful episodes; E8 search efficiency (this run's search plus
the synthetic benchmark if present). E1, E2, E4 and E7 are written first, so a later failure keeps them.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import sys
import time
import warnings
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.phases.fit_head import psi
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table

LABELS = {
    "vla": "VLA",
    "vla_sft": "VLA-SFT",
    "base": "Base",
    "sft": "SFT",
    "rft": "RFT",
    "cp": "CP",
    "nr": "NR",
}
NOT_BUILT: dict[str, str] = {}
"""Methods listed in a config that this backend cannot build yet (skipped, with the reason in E1's notes)."""

VLA_SFT_OPENPI = (
    "VLA-SFT skipped: vla is 'openpi', and only the built-in VLA is fine-tuned in-process. For pi0.5, export "
    "the successful l* rollouts of D_RFT with `vlasteer export-lerobot --store RUN/store --out RUN/lerobot` "
    "(docs/rollouts.md, LeRobot export), fine-tune with openpi's scripts/train.py on that dataset, serve the "
    "result and evaluate it with --evaluate.methods vla --vla-url (docs/libero.md)."
)


def not_built(run: RunDir) -> dict[str, str]:
    """``NOT_BUILT`` plus the methods this run's VLA cannot build (vla_sft with an openpi VLA)."""
    out = dict(NOT_BUILT)
    if run.config.vla == "openpi":
        out.setdefault("vla_sft", VLA_SFT_OPENPI)
    return out


def source_factory(run: RunDir, method: str):
    from vlasteer.phases.factories import closed_loop
    from vlasteer.phases.factories import steered
    from vlasteer.rollouts.language_sources import TaskInstruction

    d = run.config.device
    if method in ("vla", "vla_sft"):
        return TaskInstruction
    if method == "base":
        from vlasteer.phases.pipeline import ensure_base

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


def _combos(run: RunDir) -> tuple[list[tuple[str, str, str]], list[tuple[str, str, str]]]:
    e = run.config.evaluate
    main = list(itertools.product(e.conditions, e.perturbations, run.config.exp.tasks))
    compose = [(e.compose_condition, "nominal", t) for t in e.compose_tasks]
    return main, compose


def rollouts(run: RunDir) -> dict[tuple[str, str, str, str], list[Any]]:
    """(method, condition, perturbation, task) -> results, for every method and combination (stored)."""
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.rollout import RolloutConfig

    c, e = run.config, run.config.evaluate
    first = stage_seed("evaluate", c.seed, c.seed_block)
    main, compose = _combos(run)
    skip = not_built(run)
    plan = [(m, combo, e.rollouts) for m in e.methods if m not in skip for combo in main]
    plan += [(m, combo, e.compose_rollouts) for m in e.compose_methods if m not in skip for combo in compose]
    rollout = RolloutConfig(progress=False, rng_seed=c.seed)
    # Same seeds across methods, so a framed VLA episode and a framed CP episode of one spec make a
    # side-by-side clip in the report; only the nominal instruction is framed, to keep the store small.
    framed = RolloutConfig(progress=False, rng_seed=c.seed, record_frames=True)
    vlas = {m: run.vla_factory() for m, _, _ in plan}
    if "vla_sft" in vlas:
        from vlasteer.phases.factories import builtin_vla
        from vlasteer.phases.vla_sft import train_vla_sft

        vlas["vla_sft"] = partial(builtin_vla, str(train_vla_sft(run)))
    jobs = [
        Job(
            name=f"eval/{m}/{cond}/{pert}/{task}",
            env=run.env_factory(),
            vla=vlas[m],
            source=source_factory(run, m),
            specs=tuple(EpisodeSpec(task, cond, first + i, pert) for i in range(n)),
            rollout=framed if m in e.clip_methods and pert == "nominal" else rollout,
            meta={"stage": "evaluate", "method": m},
        )
        for m, (cond, pert, task), n in plan
    ]
    results = run.run_jobs(jobs)
    return {(m, *combo): rs for (m, combo, _), rs in zip(plan, results, strict=True)}


def _cell(results: Sequence[Any]) -> Cell:
    ok = [r for r in results if r.ok]
    return Cell.success_rate(sum(r.success for r in ok), len(ok))


def _pool(res: dict, method: str, **where: str) -> list[Any]:
    keys = ("condition", "perturbation", "task")
    out = []
    for (m, *combo), rs in res.items():
        if m == method and all(combo[keys.index(k)] == v for k, v in where.items()):
            out.extend(rs)
    return out


def _scene(run: RunDir, condition: str) -> str:
    return f"{condition} (ID)" if condition == run.config.exp.condition else f"{condition} (OOD)"


def experiment_e1(run: RunDir, res: dict, methods: list[str]) -> Experiment:
    e = run.config.evaluate
    tasks = run.config.exp.tasks
    cols = ("condition", *[LABELS[m] for m in methods])
    by_cond = tuple(
        (_scene(run, cond), *[_cell(_pool(res, m, condition=cond)) for m in methods]) for cond in e.conditions
    )
    pooled = (
        (
            "all",
            *[_cell([r for cond in e.conditions for r in _pool(res, m, condition=cond)]) for m in methods],
        ),
    )
    by_pert = tuple(
        (
            p,
            *[
                _cell([r for cond in e.conditions for r in _pool(res, m, condition=cond, perturbation=p)])
                for m in methods
            ],
        )
        for p in e.perturbations
    )
    by_task = tuple(
        (
            t,
            *[
                _cell([r for cond in e.conditions for r in _pool(res, m, condition=cond, task=t)])
                for m in methods
            ],
        )
        for t in tasks
    )
    series = [
        {
            "method": m,
            "condition": cond,
            "perturbation": p,
            "task": t,
            "successes": int(sum(r.success for r in rs if r.ok)),
            "n": int(sum(r.ok for r in rs)),
            "errors": int(sum(not r.ok for r in rs)),
        }
        for (m, cond, p, t), rs in res.items()
        if t in tasks
    ]
    notes = [
        f"{e.rollouts} rollouts per (method, condition, perturbation, task) on identical seeds; success ± binomial s.e.",
        f"ID/OOD relative to the LFP's training scene ({run.config.exp.condition!r}); 'nominal' is the VLA's own scene.",
    ]
    skip = not_built(run)
    notes += [skip[m] for m in run.config.evaluate.methods if m in skip]
    if "vla_sft" in methods:
        notes.append(
            "VLA-SFT: the built-in VLA fine-tuned by flow-matching behaviour cloning on the successful ℓ* rollouts "
            f"of D_RFT (the same episodes RFT trains on), {run.config.vla_sft.steps} steps, told the task instruction."
        )
    return Experiment(
        "E1",
        "Success by visual condition for every method",
        tables=(
            Table("Success rate by condition (pooled over tasks and paraphrases)", cols, by_cond + pooled),
            Table(
                "Success rate by semantic perturbation (pooled over conditions and tasks)",
                ("perturbation", *cols[1:]),
                by_pert,
            ),
            Table(
                "Success rate by task (pooled over conditions and paraphrases)", ("task", *cols[1:]), by_task
            ),
        ),
        series={"success": series, "id_conditions": [run.config.exp.condition]},
        notes=tuple(notes),
    )


def experiment_e2(run: RunDir, res: dict) -> Experiment:
    e = run.config.evaluate
    methods = [m for m in e.compose_methods if m not in not_built(run)]
    rows = tuple(
        (t, *[_cell(res.get((m, e.compose_condition, "nominal", t), [])) for m in methods])
        for t in e.compose_tasks
    )
    pooled = (
        "all",
        *[
            _cell([r for t in e.compose_tasks for r in res.get((m, e.compose_condition, "nominal", t), [])])
            for m in methods
        ],
    )
    return Experiment(
        "E2",
        "Novel task composition",
        tables=(
            Table(
                f"Compose tasks in {e.compose_condition!r}, nominal instruction",
                ("task", *[LABELS[m] for m in methods]),
                (*rows, pooled),
            ),
        ),
        series={
            "success": [
                {
                    "method": m,
                    "task": t,
                    "successes": int(
                        sum(r.success for r in res.get((m, e.compose_condition, "nominal", t), []) if r.ok)
                    ),
                    "n": int(sum(r.ok for r in res.get((m, e.compose_condition, "nominal", t), []))),
                }
                for m in methods
                for t in e.compose_tasks
            ]
        },
        notes=(f"{e.compose_rollouts} rollouts per (method, task); the LFP never saw these tasks.",),
    )


def experiment_e7(run: RunDir, res: dict, methods: list[str]) -> Experiment:
    e = run.config.evaluate

    def length(rs: Sequence[Any]) -> Cell:
        lens = [r.length for r in rs if r.ok and r.success]
        if not lens:
            return Cell(math.nan, 0.0, 0)
        se = float(np.std(lens, ddof=1) / math.sqrt(len(lens))) if len(lens) > 1 else 0.0
        return Cell(float(np.mean(lens)), se, len(lens))

    rows = tuple(
        (_scene(run, cond), *[length(_pool(res, m, condition=cond)) for m in methods])
        for cond in e.conditions
    )
    rows += (
        (
            "all",
            *[length([r for cond in e.conditions for r in _pool(res, m, condition=cond)]) for m in methods],
        ),
    )
    return Experiment(
        "E7",
        "Mean length of successful trajectories (control steps)",
        tables=(
            Table(
                "Mean successful episode length (steps)",
                ("condition", *[LABELS[m] for m in methods]),
                rows,
                percent=False,
            ),
        ),
        series={
            "lengths": [
                {
                    "method": m,
                    "condition": cond,
                    "lengths": [int(r.length) for r in _pool(res, m, condition=cond) if r.ok and r.success],
                }
                for m in methods
                for cond in e.conditions
            ]
        },
        notes=("Only successful episodes count; ± is the standard error of the mean.",),
    )


def experiment_e4(run: RunDir, res: dict) -> Experiment | None:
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
    main, _ = _combos(run)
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
    success = tuple((LABELS[m], _cell([r for combo in main for r in res[(m, *combo)]])) for m in methods)
    steer_rate = tuple(
        (
            LABELS[m],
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
            "confusion": conf_series,
            "success": dict(success),
            "fpr": {name: cm["fpr"] for name, cm in conf_series.items()},
            "test_examples": [
                {"combo": r["combo"], "score": float(s), "delta_hat": r["delta_hat"]}
                for r, s in zip(rows, scores, strict=True)
            ],
        },
        notes=tuple(notes),
    )


VARIANTS = {"open_loop": "static", "phrase": "phrase", "trajectory": "trajectory"}
"""E5 row -> search mode: a static rewrite held open-loop, phrase-level and trajectory-level sequences."""


def ablation_tasks(run: RunDir) -> list[str]:
    """E5's tasks: ``evaluate.ablation_tasks``, or every training task when it is empty."""
    chosen = run.config.evaluate.ablation_tasks or run.config.exp.tasks
    extra = [t for t in chosen if t not in run.config.exp.tasks]
    if extra:
        raise ConfigError(
            f"evaluate.ablation_tasks names {extra}, which are not training tasks (exp.tasks = "
            f"{list(run.config.exp.tasks)}); E5 searches only training tasks"
        )
    return list(chosen)


def experiment_e5(run: RunDir) -> Experiment:
    """The search ablation: search in each mode, replay each mode's ℓ* on fresh seeds against the VLA, and
    (``evaluate.ablation_distilled``) distil each mode into its own calibrated policy, run closed loop."""
    from vlasteer.phases.presets import parse_context
    from vlasteer.phases.search import context_id
    from vlasteer.phases.search import results_path
    from vlasteer.phases.search import run_search
    from vlasteer.phases.search import variant
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import OpenLoopSequence
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import RolloutConfig

    t0 = time.perf_counter()
    c, e = run.config, run.config.evaluate
    tasks = ablation_tasks(run)
    best: dict[str, dict[tuple[str, str], list[str]]] = {}
    summaries: dict[str, dict] = {}
    for name, mode in VARIANTS.items():
        other = variant(run, mode)
        if mode != c.search.mode:  # the ablation searches cover only E5's tasks
            other = RunDir(dataclasses.replace(other.config, exp=dataclasses.replace(c.exp, tasks=tasks)))
            other.__dict__["store"] = run.store
        path = results_path(other)
        summary = json.loads(path.read_text()) if path.is_file() else None
        found = {(s["task"], s["context"]) for s in summary["searches"]} if summary else set()
        if not {(t, ctx) for t in tasks for ctx in c.search.contexts} <= found:
            summary = run_search(other)  # resumes each (task, context) from its saved search state
        summaries[name] = summary
        best[name] = {(s["task"], s["context"]): s["best_sequence"] for s in summary["searches"]}
    seconds = {"search": round(time.perf_counter() - t0, 1)}
    t1 = time.perf_counter()
    first = stage_seed("evaluate", c.seed, c.seed_block) + 20_000
    rollout = RolloutConfig(progress=False, rng_seed=c.seed)
    plan = []
    for task in tasks:
        for context in c.search.contexts:
            cond, pert = parse_context(context)
            specs = tuple(EpisodeSpec(task, cond, first + i, pert) for i in range(e.ablation_rollouts))
            sources = {"vla": TaskInstruction}
            sources.update({n: partial(OpenLoopSequence, tuple(best[n][(task, context)])) for n in VARIANTS})
            for name, source in sources.items():
                job = Job(
                    name=f"eval/ablation/{name}/{task}/{context_id(context)}",
                    env=run.env_factory(),
                    vla=run.vla_factory(),
                    source=source,
                    specs=specs,
                    rollout=rollout,
                    meta={"stage": "evaluate", "ablation": name},
                )
                plan.append(((name, task, context), job))
    results = run.run_jobs([job for _, job in plan])
    by = {key: rs for (key, _), rs in zip(plan, results, strict=True)}
    seconds["replay"] = round(time.perf_counter() - t1, 1)
    names = ["vla", *VARIANTS]
    label = {
        "vla": "VLA (task instruction)",
        "open_loop": "open-loop static rewrite",
        "phrase": "phrase-level (open-loop replay of ℓ*)",
        "trajectory": "trajectory-level (open-loop replay of ℓ*)",
    }
    pooled = {n: _cell([r for (m, _, _), rs in by.items() if m == n for r in rs]) for n in names}
    rows = tuple((label[n], pooled[n]) for n in names)
    per_task = tuple(
        (f"{t} @ {ctx}", *[_cell(by[(n, t, ctx)]) for n in names]) for t in tasks for ctx in c.search.contexts
    )
    tables = [
        Table("Success of each search space's ℓ* (fresh seeds, pooled)", ("variant", "success"), rows),
        Table("Per (task, context)", ("(task, context)", *[label[n] for n in names]), per_task),
    ]
    series: dict[str, Any] = {"success": {n: pooled[n] for n in VARIANTS}, "vla": pooled["vla"]}
    notes = [
        f"Replay: each variant is searched with the same allocation ({c.search.arm.method}) over "
        f"{c.search.candidates} rewrites; its ℓ* is then replayed open-loop by replan step on "
        f"{e.ablation_rollouts} fresh seeds per (task, context), the same seeds for every variant; tasks: "
        f"{', '.join(tasks)}"
        + ("" if tuple(tasks) == tuple(c.exp.tasks) else " (evaluate.ablation_tasks)")
        + ".",
    ]
    if e.ablation_distilled:
        from vlasteer.phases.ablation import run_distilled

        d = run_distilled(run, summaries, VARIANTS, tasks)
        tables.insert(0, _distilled_table(d))
        series["distilled"] = d
        seconds.update({f"distilled_{k}": v for k, v in d["seconds"].items() if not isinstance(v, dict)})
        notes.insert(0, _distilled_note(run, d))
        notes += [f"{n} was not distilled: {why}" for n, why in d["not_distilled"].items()]
        notes += [
            f"{n}'s calibration warning: {t['threshold']['warning']}"
            for n, t in d["training"].items()
            if (t.get("threshold") or {}).get("warning")
        ]
    else:
        notes.append(
            "Only the replay was run (evaluate.ablation_distilled is off): the selected sequences are compared "
            "directly, which isolates the search space but not the distillation the paper's table includes."
        )
    seconds["total"] = round(time.perf_counter() - t0, 1)
    series["seconds"] = seconds
    return Experiment(
        "E5",
        "Search ablation: static rewrite, phrase-level and trajectory-level language",
        tables=tuple(tables),
        series=series,
        notes=tuple(notes),
    )


DISTILLED_LABELS = {
    "open_loop": "OL (static rewrite)",
    "phrase": "Phrase (CL)",
    "trajectory": "Traj. (CL)",
}


def _distilled_table(d: dict) -> Table:
    """The paper's "search ablations" table: each variant's calibrated policy, success and refusal %."""
    rows = [("VLA (task instruction)", d["vla"], "—")]
    for name, text in DISTILLED_LABELS.items():
        if name in d["success"]:
            rows.append((text, d["success"][name], d["refusal"][name]))
        else:
            rows.append((text, "not distilled", "—"))
    return Table(
        "Search ablations, distilled: each variant's calibrated policy (CP), success and refusal (%)",
        ("variant", "SR", "refusal"),
        tuple(rows),
        caption="OL: open loop (the LFP speaks at o_0 and holds it); CL: closed loop.",
    )


def _distilled_note(run: RunDir, d: dict) -> str:
    c = run.config
    combos = len(d["conditions"]) * len(d["perturbations"]) * len(d["tasks"])
    trained = {n: t for n, t in d["training"].items() if not t.get("own") and "error" not in t}
    detail = "; ".join(
        f"{n}: {t['d_rft_rows']} D_RFT rows, {(t.get('train') or {}).get('steps', '?')} steps, "
        f"q̂ = {t['threshold']['q_hat']}"
        for n, t in trained.items()
    )
    return (
        "Distilled (the paper's table): trajectory is the run's own π^RFT, head and q̂; phrase and the static "
        f"rewrite are each distilled from their own search: D_RFT of K' = {c.rft.rollouts} successful ℓ* "
        f"rollouts per (task, context), π^RFT fine-tuned from π^SFT with rft.train"
        + (f" ({detail})" if detail else "")
        + f", the head on that variant's D_Δ, q̂ at α = {c.calibrate.alpha} on the calibration grid restricted to E5's "
        f"tasks (RUN/ablation/<variant>/). Each calibrated policy steers where ψ ≥ q̂, else gives the task "
        f"instruction; refusal = episodes the gate refused. {d['rollouts']} rollouts per "
        f"(variant, condition, perturbation, task) on the evaluate stage's seeds, pooled over {combos} "
        f"combinations ({', '.join(d['conditions'])} × {', '.join(d['perturbations'])} × "
        f"{', '.join(d['tasks'])}); success ± binomial s.e."
    )


E6_CONFIGS = {"vla_only": "VLA only", "sync": "steered sync", "async": "steered async"}


def experiment_e6(run: RunDir) -> Experiment:
    """Latency per replan step and success: the VLA alone, and steered by the run's π^RFT (sync, async)."""
    from vlasteer.deploy.latency import measure
    from vlasteer.deploy.steer import SteerConfig
    from vlasteer.deploy.steer import make_gate
    from vlasteer.envs.tabletop import CONTROL_HZ
    from vlasteer.phases import factories
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import run_episodes

    c, e = run.config, run.config.evaluate
    tasks = c.exp.tasks
    first = stage_seed("evaluate", c.seed, c.seed_block) + 40_000

    def specs_for(rep: int) -> list[EpisodeSpec]:
        return [
            EpisodeSpec(
                tasks[i % len(tasks)], c.exp.condition, first + 1000 * rep + i, e.latency_perturbation
            )
            for i in range(e.latency_episodes)
        ]

    env = run.env_factory(min(c.batch_size, e.latency_episodes))()
    vla = run.vla_factory()()
    policy = factories.lfp(str(require(run.checkpoint("rft"), "rft")), c.device)
    # NR with the run's head: ψ is computed at o_0 (its cost is in the first step) and every episode steers
    gate = make_gate(
        SteerConfig(variant="NR"), policy, factories.head(str(require(run.head_path, "fit-head")))
    )
    # warm-up: the first torch calls are slow and would bias whichever arm ran first
    warm = specs_for(99)[: env.num_envs]
    run_episodes(env, vla, TaskInstruction(), warm, rng_seed=c.seed, max_steps=10, progress=False)
    policy.generate(env.observe(), [s.task for s in warm])
    period = vla.metadata.replan_steps / CONTROL_HZ
    t0 = time.perf_counter()
    rows = measure(
        env,
        vla,
        [("vla_only", None), ("sync", "rft"), ("async", "rft")],
        specs_for,
        regimes=e.latency_regimes,
        repeats=1,
        period_s=period,
        seed=c.seed,
        lfp={"rft": policy},
        gate=gate,
        max_steps=e.latency_max_steps,
        progress=c.progress,
    )
    seconds = time.perf_counter() - t0

    def ms(value: float) -> float | None:
        return float(value) if math.isfinite(value) else None

    series = []
    for r in rows:
        steered = r["arm"] != "vla_only"
        series.append(
            {
                "config": E6_CONFIGS[r["arm"]],
                "mode": r["regime"],
                "regime": r["regime"],
                "vla_ms": ms(r["vla_ms"]),
                "lfp_ms": ms(r["lfp_ms_critical_path"]) if steered else None,
                "lfp_ms_off_path": ms(r.get("lfp_ms_off_path", math.nan)),
                "staleness_replans": ms(r.get("staleness_replans", math.nan)),
                "env_ms": ms(r["env_ms"]),
                "robot_clock_wait_ms": ms(r["robot_clock_wait_ms"]),
                "total_ms": ms(r["total_ms"]),
                "replan_hz": ms(r["replan_hz"]),
                "hz_vs_vla_only": ms(r["hz_vs_vla_only"]),
                "replan_rounds": int(r["replan_rounds"]),
                "successes": round(r["success"] * r["episodes"]) if r["episodes"] else 0,
                "n": int(r["episodes"]),
                "errors": int(r["errors"]),
            }
        )

    def opt(value: float | None, se: float = 0.0) -> Cell | str:
        return "—" if value is None else Cell(value, se, 0)

    tables = []
    for regime in e.latency_regimes:
        tables.append(
            Table(
                f"Per replan step, {regime} regime"
                + (f" (each replan round ≥ {period * 1e3:.0f} ms)" if regime == "paced" else ""),
                (
                    "config",
                    "VLA ms",
                    "LFP ms (critical path)",
                    "total ms",
                    "replan Hz",
                    "LFP ms (off path)",
                    "staleness",
                ),
                tuple(
                    (
                        r["config"],
                        opt(r["vla_ms"]),
                        opt(r["lfp_ms"]),
                        opt(r["total_ms"]),
                        opt(r["replan_hz"]),
                        opt(r["lfp_ms_off_path"]),
                        opt(r["staleness_replans"]),
                    )
                    for r in series
                    if r["regime"] == regime
                ),
                percent=False,
            )
        )
        tables.append(
            Table(
                f"Success, {regime} regime",
                ("config", "success"),
                tuple(
                    (r["config"], Cell.success_rate(r["successes"], r["n"]))
                    for r in series
                    if r["regime"] == regime
                ),
            )
        )
    capped = f", each capped at {e.latency_max_steps} control steps" if e.latency_max_steps else ""
    notes = [
        f"{e.latency_episodes} episodes per (config, regime){capped}, training tasks in turn, scene "
        f"{c.exp.condition!r} (the LFP's training scene), instruction {e.latency_perturbation!r}; one batch of "
        f"{env.num_envs} environments, so one replan round is one batched VLA (and LFP) call.",
        "Steered configs run the run's π^RFT with its improvement head as an NR gate (ψ computed at o_0, every "
        "episode steers), so the LFP is on every replan step: sync waits for ℓ_t, async (vlasteer.deploy.steer.AsyncLFP) "
        "never waits (its generate time is 'off path'; staleness = replan steps between the observation an ℓ "
        "was computed from and its use).",
        "total ms = wall time per replan round, everything included (VLA, LFP on the path, environment, clock "
        "waits); replan Hz = rounds per second. paced: every round takes at least h / CONTROL_HZ, as on a robot.",
        f"Measured on this run's machine ({c.device} LFP, built-in VLA) in {seconds:.0f} s; timings are from one "
        "run each (no repeats), so load from other processes shows up in them.",
    ]
    return Experiment(
        "E6",
        "Inference latency per replan step: VLA only, steered synchronous and asynchronous",
        tables=tuple(tables),
        series={"latency": series, "paced_period_ms": period * 1e3},
        notes=tuple(notes),
    )


def experiment_e8(run: RunDir) -> Experiment:
    path = run.path("search", "results.json")
    rows, series = [], {}
    if path.is_file():
        res = json.loads(path.read_text())
        for s in res["searches"]:
            rows.append(
                (
                    f"{s['task']} @ {s['context']}",
                    res["method"],
                    s["spent"],
                    s["base"]["pulls"],
                    s["best"],
                    Cell(s["delta_hat"], s["delta_se"], 0),
                )
            )
        series["run_searches"] = res["searches"]
    tables = [
        Table(
            "This run's searches",
            ("(task, context)", "method", "candidate rollouts", "base rollouts", "ℓ*", "Δ̂(ℓ*)"),
            tuple(rows),
        )
    ]
    notes = [
        "This run's searches use one method; compare methods with `vlasteer search --search.arm.method lucb`."
    ]
    bench = Path(__file__).resolve().parents[3] / "docs" / "results" / "search_efficiency.json"
    if bench.is_file():
        data = json.loads(bench.read_text())
        tables.append(
            Table(
                "Synthetic bandits (bench/search_efficiency.py): rollouts spent vs P(best chosen)",
                ("scenario / method", "rollouts", "P(best)", "P(within 0.05)", "regret"),
                tuple(
                    (
                        f"{r['scenario']} / {r['method']}",
                        Cell(r["spent"], r.get("spent_se", 0.0), 0),
                        Cell(r["hit"], r.get("hit_se", 0.0), 0),
                        Cell(r["good"], r.get("good_se", 0.0), 0),
                        Cell(r["regret"], r.get("regret_se", 0.0), 0),
                    )
                    for r in data["rows"]
                ),
                percent=False,
            )
        )
        series["synthetic"] = data["rows"]
        notes.append(
            f"The method comparison is imported from {bench.name} ({data.get('note', '')}), not measured on this run's tabletop."
        )
    tabletop = bench.with_name("search_efficiency_tabletop.json")
    if tabletop.is_file():
        data = json.loads(tabletop.read_text())
        pooled = [r for r in data["rows"] if r["problem"] == "all"]
        tables.append(
            Table(
                "Tabletop searches (bench/search_efficiency_tabletop.py), pooled over its problems: "
                "rollouts spent vs P(chosen within 0.05 of the true best)",
                ("method", "rollouts", "rounds", "P(within 0.05)", "regret", "winner's-curse bias of Δ̂"),
                tuple(
                    (
                        r["method"],
                        Cell(r["spent"], r.get("spent_se", 0.0), 0),
                        Cell(r["rounds"], r.get("rounds_se", 0.0), 0),
                        Cell(r["good"], r.get("good_se", 0.0), 0),
                        Cell(r["regret"], r.get("regret_se", 0.0), 0),
                        Cell(r["bias"], r.get("bias_se", 0.0), 0),
                    )
                    for r in pooled
                ),
                percent=False,
            )
        )
        series["tabletop"] = pooled
        met = {m: v["met"] for m, v in data.get("verdicts", {}).items()}
        notes.append(
            f"The tabletop comparison is imported from {tabletop.name} ({len(data['problems'])} (task, context) "
            "problems, truth from separate rollouts; docs/calibration.md), measured with the shipped VLA, not "
            f"this run's. Target (adaptive as good with at most half of SH's rollouts) met by: "
            f"{', '.join(m for m, ok in met.items() if ok) or 'none'}."
        )
    return Experiment(
        "E8",
        "Search efficiency: successive halving against an adaptive method",
        tables=tuple(tables),
        series=series,
        notes=tuple(notes),
    )


def run_evaluate(run: RunDir) -> dict[str, str]:
    t0 = time.perf_counter()
    e = run.config.evaluate
    main, compose = _combos(run)
    methods = [m for m in e.methods if m not in not_built(run)]
    total = len(methods) * len(main) * e.rollouts + len(e.compose_methods) * len(compose) * e.compose_rollouts
    header(
        8,
        "evaluate",
        f"{len(methods)} methods x {len(main)} combinations x {e.rollouts} + Compose",
        rollouts=total,
    )
    from vlasteer.phases.scaling import check_sizes
    from vlasteer.phases.scaling import experiment_e3

    check_sizes(run)  # before any rollout: a size D_RFT cannot supply is a config error
    if e.ablation:
        ablation_tasks(run)
    if e.latency:
        from vlasteer.errors import check_name

        check_name("evaluate.latency_perturbation", e.latency_perturbation, run.benchmark.perturbations)
    res = rollouts(run)
    written = {}
    train = {k: v for k, v in res.items() if k[3] in run.config.exp.tasks and k[1:] in set(main)}
    exps = [experiment_e1(run, train, methods), experiment_e2(run, res), experiment_e7(run, train, methods)]
    e4 = experiment_e4(run, train)
    if e4 is not None:
        exps.append(e4)
    for x in exps:  # written as they finish, so a later experiment's failure keeps these
        written[x.id] = str(x.save(run.root))
    later = []
    if e.scaling_sizes:
        later.append(experiment_e3)
    if e.ablation:
        later.append(experiment_e5)
    if e.latency:
        later.append(experiment_e6)
    later.append(experiment_e8)
    seconds = {"E1,E2,E4,E7": round(time.perf_counter() - t0, 1)}
    for make in later:
        t1 = time.perf_counter()
        x = make(run)
        written[x.id] = str(x.save(run.root))
        seconds[x.id] = round(time.perf_counter() - t1, 1)
    run.mark_finished(
        "evaluate", time.perf_counter() - t0, experiments=sorted(written), experiment_seconds=seconds
    )
    print(f"evaluate: wrote {', '.join(sorted(written))} to {run.path('metrics')}", file=sys.stderr)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(
        argv,
        "vlasteer evaluate",
        "Evaluate every method on identical seeds; write E1-E4, E6-E8 (and E5 with --evaluate.ablation).",
    )
    run_evaluate(open_run(cfg))
    return 0
