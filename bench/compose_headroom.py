"""Which Compose tasks leave language room to help the built-in VLA? Instruction against oracle subtasks.

    OMP_NUM_THREADS=1 .venv/bin/python bench/compose_headroom.py --seed-block development \
        --json docs/results/compose_headroom.json

Every Compose task of the tabletop registry, and the candidates below that are not in it, is rolled
``--episodes`` times in the LFP's training scene (``viewpoint``) with the task instruction and with the
oracle subtask schedule (``OracleSubtasks``: the best a perfect narrator could say, in the instruction's
order), on the same seeds. The paired difference oracle − instruction, with its 95 % interval, is the
room a language policy has on that task (docs/tabletop.md, "Choosing the Compose tasks").

The rule a candidate had to pass to join the registry (2026-12-18): oracle − instruction ≥ +10 pp with
the interval above zero, on the development block. Only ``mug_plate_reverse`` passed; it was added. The
rule looks at the VLA and the oracle only, never at an LFP or the method.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import COMPOSE_TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.envs.tabletop import tasks as T
from vlasteer.ledger import add_seed_block_flags
from vlasteer.ledger import bench_ledger
from vlasteer.ledger import record_bench
from vlasteer.phases.rundir import block_seed
from vlasteer.rollouts.language_sources import OracleSubtasks
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.stats.paired import paired_difference
from vlasteer.stats.paired import verdict
from vlasteer.vlas.builtin import load_builtin_vla

P, R, C = T.P, T.R, T.C
CANDIDATES = (
    # unseen orders of training tasks
    T._t(
        "can_basket_reverse",
        "can_basket",
        "put both the yellow can and the red can in the basket",
        [(P, "yellow can", "basket"), (P, "red can", "basket")],
        300,
        split="compose",
    ),
    T._t(
        "marker_block_reverse",
        "marker_block",
        "place the green block and the marker on the plate",
        [(P, "green block", "plate"), (P, "marker", "plate")],
        300,
        split="compose",
    ),
    # new pairings
    T._t(
        "red_cube_mug",
        "cube_mug",
        "place the red cube in the blue mug then the blue mug in the orange basket",
        [(P, "red cube", "blue mug"), (P, "blue mug", "orange basket")],
        300,
        split="compose",
    ),
    T._t(
        "green_mug_microwave",
        "microwave",
        "place the green mug on top of the microwave and close the microwave door",
        [(P, "green mug", "microwave"), (C, "microwave")],
        300,
        split="compose",
    ),
    T._t(
        "bowl_plate",
        "marker_block",
        "put the blue bowl on the plate",
        [(P, "blue bowl", "plate")],
        300,
        split="compose",
    ),
)
"""Candidates that are not in the registry (they failed the rule), kept so the table can be remade."""
SEED0 = 940_000
"""Clear of the VLA's demonstrations, every pipeline stage's seeds and the other benches' (in the evaluation
block; the other blocks move it by their offset, ``phases/rundir.block_seed``)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40, help="paired episodes per task and prompting")
    ap.add_argument("--condition", default="viewpoint", help="the scene (default: the LFP's training scene)")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--json", default="", help="write the table here")
    add_seed_block_flags(ap)
    args = ap.parse_args()
    ledger = bench_ledger(ap, args)
    first = block_seed(SEED0, args.seed_block)
    torch.set_num_threads(1)
    for task in CANDIDATES:
        T.TASKS.setdefault(task.name, task)  # this process only; the registry file is unchanged
    names = [t.name for t in CANDIDATES] + list(COMPOSE_TASKS)
    vla = load_builtin_vla(None)
    env = TabletopEnv(num_envs=args.batch_size, config=TabletopConfig(image_size=vla.cfg.image_size))
    specs = [
        EpisodeSpec(t, args.condition, first + i, "nominal") for t in names for i in range(args.episodes)
    ]
    t0 = time.time()
    success = {}
    for prompting, source in (("instruction", TaskInstruction()), ("oracle", OracleSubtasks())):
        res = run_episodes(env, vla, source, specs, rng_seed=0, progress=True)
        success[prompting] = np.array([r.success for r in res], float).reshape(len(names), -1)
    rows = []
    for i, name in enumerate(names):
        d = paired_difference(list(success["oracle"][i]), list(success["instruction"][i]))
        room = d.mean >= 0.10 and d.lo > 0
        rows.append(
            {
                "task": name,
                "in_registry": name in COMPOSE_TASKS,
                "instruction": float(success["instruction"][i].mean()),
                "oracle": float(success["oracle"][i].mean()),
                "oracle_minus_instruction": {"mean": d.mean, "lo": d.lo, "hi": d.hi, "verdict": verdict(d)},
                "passes_rule": bool(room),
            }
        )
        print(
            f"{name:22s} {'registry ' if name in COMPOSE_TASKS else 'candidate'} instruction "
            f"{rows[-1]['instruction']:.2f}  oracle {rows[-1]['oracle']:.2f}  oracle - instruction "
            f"{100 * d.mean:+.1f} pp [{100 * d.lo:+.1f}, {100 * d.hi:+.1f}]{'  room' if room else ''}"
        )
    out = {
        "episodes_per_task": args.episodes,
        "condition": args.condition,
        "seed_block": args.seed_block,
        "first_seed": first,
        "rule": "oracle - instruction >= +10 pp with the paired 95 % interval above 0",
        "rows": rows,
        "seconds": round(time.time() - t0, 1),
    }
    if args.json:
        write_json(args.json, out)
    record_bench(ledger, "bench/compose_headroom", out, seed=0)


if __name__ == "__main__":
    main()
