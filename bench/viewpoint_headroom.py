"""How much of the built-in VLA's loss in a camera/background change can language win back?

    OMP_NUM_THREADS=1 .venv/bin/python bench/viewpoint_headroom.py --json docs/results/viewpoint_headroom.json
    ... --seed-block development|sealed    # sealed: a final run, appended to docs/results/sealed_runs.jsonl

For each variant of the LFP's training scene (the shipped ``viewpoint`` condition and the designs it was
chosen from), every training task is rolled ``--episodes`` times with the task instruction and with the
oracle subtask schedule (``OracleSubtasks``: the best a perfect narrator could say), on the same seeds.
A usable LFP scene lowers the task-instruction success (out of distribution) and keeps a gap to the
oracle (language can help): docs/tabletop.md, "Choosing the viewpoint condition".
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TRAIN_TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.envs.tabletop import conditions
from vlasteer.ledger import add_seed_block_flags
from vlasteer.ledger import bench_ledger
from vlasteer.ledger import record_bench
from vlasteer.phases.rundir import block_seed
from vlasteer.rollouts.language_sources import OracleSubtasks
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.vlas.builtin import load_builtin_vla

FIRST_DESIGN = {"camera_rotation_deg": 28.0, "background": (120, 132, 150), "texture_contrast": 0.22}
VARIANTS: dict[str, dict] = {
    "28deg_slate_checker_c0.22 (first design)": FIRST_DESIGN,
    "15deg_slate_checker_c0.22": {**FIRST_DESIGN, "camera_rotation_deg": 15.0},
    "20deg_plain_slate": {**FIRST_DESIGN, "camera_rotation_deg": 20.0, "texture": "plain"},
    "28deg_plain_wood": {**FIRST_DESIGN, "texture": "plain", "background": (196, 164, 120)},
    "15deg_plain_wood": {
        **FIRST_DESIGN,
        "camera_rotation_deg": 15.0,
        "texture": "plain",
        "background": (196, 164, 120),
    },
    "viewpoint (shipped)": {},
}
SEED0 = 900_000
"""Far from the VLA's demonstrations and every pipeline stage's seeds (in the evaluation block; the other
blocks move it by their offset, ``phases/rundir.block_seed``)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16, help="episodes per task, variant and prompting")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--json", default="", help="write the table here")
    add_seed_block_flags(ap)
    args = ap.parse_args()
    ledger = bench_ledger(ap, args)
    first = block_seed(SEED0, args.seed_block)
    torch.set_num_threads(1)
    vla = load_builtin_vla(None)
    shipped = conditions.CONDITIONS["viewpoint"]
    env = TabletopEnv(num_envs=args.batch_size, config=TabletopConfig(image_size=vla.cfg.image_size))
    rows = []
    for label, change in VARIANTS.items():
        name = "viewpoint" if not change else "bench_" + label.split(" ")[0]
        conditions.CONDITIONS[name] = dataclasses.replace(shipped, name=name, **change)
        specs = [
            EpisodeSpec(t, name, first + i, "nominal") for t in TRAIN_TASKS for i in range(args.episodes)
        ]
        t0 = time.time()
        rates = {}
        for prompting, source in (("instruction", TaskInstruction()), ("oracle", OracleSubtasks())):
            res = run_episodes(env, vla, source, specs, rng_seed=0, progress=False)
            rates[prompting] = np.array([r.success for r in res], float).reshape(len(TRAIN_TASKS), -1).mean(1)
        row = {
            "variant": label,
            "condition": {
                k: v for k, v in dataclasses.asdict(conditions.CONDITIONS[name]).items() if k != "name"
            },
            "per_task": {
                t: {"instruction": float(a), "oracle": float(b)}
                for t, a, b in zip(TRAIN_TASKS, rates["instruction"], rates["oracle"], strict=True)
            },
            "mean_instruction": float(rates["instruction"].mean()),
            "mean_oracle": float(rates["oracle"].mean()),
            "seconds": round(time.time() - t0, 1),
        }
        rows.append(row)
        print(f"{label:45s} instruction {row['mean_instruction']:.2f}  oracle {row['mean_oracle']:.2f}")
    out = {
        "episodes_per_task": args.episodes,
        "seed_block": args.seed_block,
        "first_seed": first,
        "tasks": list(TRAIN_TASKS),
        "rows": rows,
    }
    if args.json:
        write_json(args.json, out)
    record_bench(ledger, "bench/viewpoint_headroom", out, seed=0)


if __name__ == "__main__":
    main()
