"""How well does a trained LFP narrate along its *own* closed-loop rollouts?

    OMP_NUM_THREADS=1 .venv/bin/python bench/narration_accuracy.py --lfp runs/demo/checkpoints/sft \
        --episodes 16 --json docs/results/narration_accuracy.json
    ... --seed-block development|sealed    # sealed: a final run, appended to docs/results/sealed_runs.jsonl

Offline exact match on held-out narration (bench/lfp_builtin.py) scores the LFP on states the base VLA
visited. Closed loop, the LFP's language moves the VLA into states of its own, and a wrong label there is
what stalls an episode. This rolls ``ClosedLoopLFP`` in the LFP's scene on every training task and
compares the prompt at every replan step with the simulator's current subtask (``env.current_subtask``,
recorded by the rollout engine): per task, success and the fraction of replan steps whose label agrees.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TRAIN_TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.language_policy import load
from vlasteer.ledger import add_seed_block_flags
from vlasteer.ledger import bench_ledger
from vlasteer.ledger import record_bench
from vlasteer.phases.rundir import block_seed
from vlasteer.rollouts.language_sources import ClosedLoopLFP
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.vlas.builtin import load_builtin_vla

SEED0 = 600_000
"""Far from the VLA's demonstrations and every pipeline stage's seeds (in the evaluation block; the other
blocks move it by their offset, ``phases/rundir.block_seed``)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lfp", required=True, help="a saved LFP directory (e.g. RUN/checkpoints/sft)")
    ap.add_argument("--episodes", type=int, default=16, help="closed-loop episodes per task")
    ap.add_argument("--condition", default="viewpoint", help="the scene (default: the LFP's training scene)")
    ap.add_argument("--json", default="", help="write the table here")
    add_seed_block_flags(ap)
    args = ap.parse_args()
    ledger = bench_ledger(ap, args)
    first = block_seed(SEED0, args.seed_block)
    torch.set_num_threads(1)
    vla = load_builtin_vla(None)
    specs = [
        EpisodeSpec(t, args.condition, first + i, "nominal")
        for t in TRAIN_TASKS
        for i in range(args.episodes)
    ]
    env = TabletopEnv(num_envs=min(128, len(specs)), config=TabletopConfig(image_size=vla.cfg.image_size))
    results = run_episodes(env, vla, ClosedLoopLFP(load(args.lfp)), specs, rng_seed=0, progress=True)
    rows = []
    for task in TRAIN_TASKS:
        mine = [r for r in results if r.spec.task == task and r.ok]
        agree = [np.mean([p == s for p, s in zip(r.prompts, r.subtasks, strict=False)]) for r in mine]
        rows.append(
            {
                "task": task,
                "episodes": len(mine),
                "success": float(np.mean([r.success for r in mine])),
                "label_accuracy": float(np.mean(agree)),
            }
        )
        print(
            f"{task:14s} success {rows[-1]['success']:.2f}  label accuracy {rows[-1]['label_accuracy']:.2f}"
        )
    out = {
        "lfp": args.lfp,
        "condition": args.condition,
        "seed_block": args.seed_block,
        "first_seed": first,
        "rows": rows,
    }
    if args.json:
        write_json(args.json, out)
    record_bench(ledger, "bench/narration_accuracy", out, seed=0)


if __name__ == "__main__":
    main()
