"""E5, the search ablation: search in each mode (static rewrite, phrase, trajectory), replay each mode's ℓ*
open-loop on fresh seeds against the VLA, and with ``evaluate.ablation.distilled`` distil each mode into
its own calibrated policy (``e5_distilled``) and run it closed loop (the paper's table).
"""

from __future__ import annotations

import dataclasses
import json
import time
from functools import partial
from typing import Any

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.phases.experiments.common import cell
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import stage_seed
from vlasteer.results import Episodes
from vlasteer.results import Experiment
from vlasteer.results import Table

VARIANTS = {"open_loop": "static", "phrase": "phrase", "trajectory": "trajectory"}
"""E5 row -> search mode: a static rewrite held open-loop, phrase-level and trajectory-level sequences."""


def ablation_tasks(run: RunDir) -> list[str]:
    """E5's tasks: ``evaluate.ablation.tasks``, or every training task when it is empty."""
    chosen = run.config.evaluate.ablation.tasks or run.config.exp.tasks
    extra = [t for t in chosen if t not in run.config.exp.tasks]
    if extra:
        raise ConfigError(
            f"evaluate.ablation.tasks names {extra}, which are not training tasks (exp.tasks = "
            f"{list(run.config.exp.tasks)}); E5 searches only training tasks"
        )
    return list(chosen)


def experiment_e5(run: RunDir) -> Experiment:
    """The search ablation: search in each mode, replay each mode's ℓ* on fresh seeds against the VLA, and
    (``evaluate.ablation.distilled``) distil each mode into its own calibrated policy, run closed loop."""
    from vlasteer.phases.schema import parse_context
    from vlasteer.phases.search import context_id
    from vlasteer.phases.search import results_path
    from vlasteer.phases.search import run_search
    from vlasteer.phases.search import variant
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import OpenLoopSequence
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout_config import RolloutConfig

    t0 = time.perf_counter()
    c, e = run.config, run.config.evaluate
    tasks = ablation_tasks(run)
    best: dict[str, dict[tuple[str, str], list[str]]] = {}
    summaries: dict[str, dict] = {}
    for name, mode in VARIANTS.items():
        other = variant(run, mode)
        if mode != c.search.mode:  # the ablation searches cover only E5's tasks
            other = run.with_config(
                dataclasses.replace(other.config, exp=dataclasses.replace(c.exp, tasks=tasks))
            )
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
            specs = tuple(EpisodeSpec(task, cond, first + i, pert) for i in range(e.ablation.rollouts))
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
    pooled = {n: cell([r for (m, _, _), rs in by.items() if m == n for r in rs]) for n in names}
    rows = tuple((label[n], pooled[n]) for n in names)
    per_task = tuple(
        (f"{t} @ {ctx}", *[cell(by[(n, t, ctx)]) for n in names]) for t in tasks for ctx in c.search.contexts
    )
    tables = [
        Table("Success of each search space's ℓ* (fresh seeds, pooled)", ("variant", "success"), rows),
        Table("Per (task, context)", ("(task, context)", *[label[n] for n in names]), per_task),
    ]
    series: dict[str, Any] = {
        "success": {n: pooled[n] for n in VARIANTS},
        "vla": pooled["vla"],
        "episodes": [Episodes.of(n, rs) for (n, _, _), rs in by.items() if rs],
    }
    notes = [
        f"Replay: each variant is searched with the same allocation ({c.search.arm.method}) over "
        f"{c.search.candidates} rewrites; its ℓ* is then replayed open-loop by replan step on "
        f"{e.ablation.rollouts} fresh seeds per (task, context), the same seeds for every variant; tasks: "
        f"{', '.join(tasks)}"
        + ("" if tuple(tasks) == tuple(c.exp.tasks) else " (evaluate.ablation.tasks)")
        + ".",
    ]
    if e.ablation.distilled:
        from vlasteer.phases.experiments.e5_distilled import run_distilled

        d = run_distilled(run, summaries, VARIANTS, tasks)
        tables.insert(0, _distilled_table(d))
        # the paired claims compare the distilled policies (the paper's table); the replay stays beside them
        series["replay_episodes"] = series["episodes"]
        series["episodes"] = d.pop("episodes")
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
            "Only the replay was run (evaluate.ablation.distilled is off): the selected sequences are compared "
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
