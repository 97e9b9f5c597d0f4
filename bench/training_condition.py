"""Issue 6's acceptance test: π^RFT closed loop against π^SFT and the base VLA in the LFP's training scene.

    OMP_NUM_THREADS=1 .venv/bin/python bench/training_condition.py --run runs/demo --rollouts 50 \
        --json docs/results/training_condition.json
    ... --seed-block development     # to compare designs on (choose nothing on evaluation or sealed)
    ... --seed-block sealed          # a final run: appended to docs/results/sealed_runs.jsonl

Takes a finished run directory (``vlasteer demo`` or ``vlasteer pipeline``) and rolls each method
``--rollouts`` times per training task in ``exp.condition`` with the nominal instruction, on fresh seeds
(the evaluate stage's seeds + 40 000 in ``--seed-block``, default evaluation: the E1 episodes do not use
them) that are the same for every method, so per-task differences are paired. Episodes go into the run's store under
``bench/training_condition/...``, so an interrupted run resumes.

``oracle`` is a reference arm, not a method: the VLA told the simulator's current subtask at every replan step
(``OracleSubtasks``), what a perfect narrator would say. SFT − oracle is how far π^SFT is from that
(issue 14's target: within 5 pp, pooled).

Reports per task and pooled: success ± s.e. per method, and the paired differences RFT − SFT, RFT − VLA,
SFT − VLA, CP − VLA and SFT − oracle (those whose methods ran) on shared seeds, each with its s.e., its paired 95 %
interval (``vlasteer.stats.paired``: normal, or the bootstrap over seeds below its small-n cut-off) and
the three-valued verdict of "the first beats the second".
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.ledger import add_seed_block_flags
from vlasteer.ledger import bench_ledger
from vlasteer.ledger import record_bench
from vlasteer.methods import NAMES
from vlasteer.phases.evaluate import source_factory
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import stage_seed
from vlasteer.phases.snapshot import load_snapshot
from vlasteer.rollouts.executor import Job
from vlasteer.rollouts.rollout_config import RolloutConfig
from vlasteer.stats.paired import paired_difference
from vlasteer.stats.paired import verdict

SEED_OFFSET = 40_000


def rate(x: np.ndarray) -> dict[str, float]:
    p = float(x.mean()) if len(x) else math.nan
    return {"rate": p, "se": math.sqrt(p * (1 - p) / len(x)) if len(x) else math.nan, "n": len(x)}


# (a, b) pairs reported per row when both methods ran: issue 14's acceptance reads rft − vla (held) and
# sft − vla (not contradicted); cp − vla is the gated policy's; sft − oracle is π^SFT against a perfect narrator
COMPARISONS = (("rft", "sft"), ("rft", "vla"), ("sft", "vla"), ("cp", "vla"), ("sft", "oracle"))
REFERENCES = ("oracle",)
"""Arms of this bench that are not methods of the pipeline (``vlasteer.methods``)."""


def language_source(run: RunDir, method: str):
    """The language-source factory of ``method``: the pipeline's, or the oracle's subtask schedule."""
    if method == "oracle":
        from vlasteer.rollouts.language_sources import OracleSubtasks

        return OracleSubtasks
    return source_factory(run, method)


def paired(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """a − b on shared seeds: mean, s.e., the paired 95 % interval and its three-valued verdict (a beats b)."""
    d = a.astype(float) - b.astype(float)
    ci = paired_difference(a.astype(float), b.astype(float))
    return {
        "diff": float(d.mean()),
        "se": float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan,
        "ci95": [ci.lo, ci.hi],
        "interval": ci.method,
        "verdict": verdict(ci),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="a finished run directory")
    ap.add_argument("--rollouts", type=int, default=50, help="episodes per (method, task)")
    ap.add_argument(
        "--methods",
        default="vla,sft,rft",
        help="comma-separated, from vla, base, sft, rft, cp, nr, and the reference arm oracle",
    )
    ap.add_argument("--json", default="", help="write the table here")
    add_seed_block_flags(ap)
    args = ap.parse_args()
    ledger = bench_ledger(ap, args)
    import torch

    torch.set_num_threads(1)
    cfg = replace(load_snapshot(args.run / "config.json"), run=args.run)
    run = RunDir(cfg)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    known = [m for m in (*NAMES, *REFERENCES) if m != "vla_sft"]
    unknown = [m for m in methods if m not in known]
    if unknown:
        ap.error(f"unknown --methods {', '.join(unknown)}; choose from {', '.join(known)}")
    cond, first = cfg.exp.condition, stage_seed("evaluate", cfg.seed, args.seed_block) + SEED_OFFSET
    rollout = RolloutConfig(progress=False, rng_seed=cfg.seed)
    plan = [(m, t) for m in methods for t in cfg.exp.tasks]
    # the models' identity is in the job names: a copied or redone run never reuses these episodes
    stages = json.loads((args.run / "stages.json").read_text())
    trained = {k: stages.get(k, {}).get("finished_at") for k in ("sft", "rft", "fit_head", "calibrate")}
    models = hashlib.sha1(json.dumps(trained, sort_keys=True).encode()).hexdigest()[:10]
    jobs = [
        Job(
            name=f"bench/training_condition/{models}/{m}/{t}",
            env=run.env_factory(),
            vla=run.vla_factory(),
            source=language_source(run, m),
            specs=tuple(EpisodeSpec(t, cond, first + i, "nominal") for i in range(args.rollouts)),
            rollout=rollout,
            meta={"stage": "bench", "method": m},
        )
        for m, t in plan
    ]
    results = run.run_jobs(jobs)
    outcome: dict[tuple[str, str], np.ndarray] = {}
    for key, rs in zip(plan, results, strict=True):
        by_seed = {r.spec.seed: r for r in rs}
        outcome[key] = np.array([by_seed[s].success if by_seed[s].ok else np.nan for s in sorted(by_seed)])
    rows = []
    for task in [*cfg.exp.tasks, "pooled"]:
        tasks = list(cfg.exp.tasks) if task == "pooled" else [task]
        vec = {m: np.concatenate([outcome[(m, t)] for t in tasks]) for m in methods}
        ok = np.all([~np.isnan(v) for v in vec.values()], axis=0)
        row = {"task": task, **{m: rate(vec[m][ok]) for m in methods}}
        for a, b in COMPARISONS:
            if a in vec and b in vec:
                row[f"{a}_minus_{b}"] = paired(vec[a][ok], vec[b][ok])
        rows.append(row)
    out = {
        "run": str(args.run),
        "condition": cond,
        "perturbation": "nominal",
        "seed_block": args.seed_block,
        "first_seed": first,
        "rollouts_per_task": args.rollouts,
        "methods": methods,
        "rows": rows,
    }
    header = ["task", *methods] + [f"{a}_minus_{b}" for a, b in COMPARISONS if f"{a}_minus_{b}" in rows[0]]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header))
    for r in rows:
        cells = [r["task"]] + [f"{100 * r[m]['rate']:.1f} ± {100 * r[m]['se']:.1f}" for m in methods]
        cells += [
            f"{100 * r[k]['diff']:+.1f} [{100 * r[k]['ci95'][0]:+.1f}, {100 * r[k]['ci95'][1]:+.1f}] {r[k]['verdict']}"
            for k in header[1 + len(methods) :]
        ]
        print("| " + " | ".join(cells) + " |")
    if args.json:
        write_json(args.json, out)
    record_bench(ledger, "bench/training_condition", out, seed=cfg.seed, run=args.run)
    return 0


if __name__ == "__main__":
    sys.exit(main())
