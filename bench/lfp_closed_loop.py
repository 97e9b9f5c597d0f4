"""Benchmark: a built-in LFP steering the built-in VLA closed-loop, against the base VLA, per task.

The LFP generates l_t at every replan step from the current observation (``ClosedLoopLFP``); the base
VLA is told the task instruction throughout (``TaskInstruction``). Both arms run the same episode
seeds (paired), above the VLA's training seed space, in each condition asked for. Success rates come
with binomial standard errors; infrastructure errors are excluded and counted.

Usage (LFP from ``vlasteer sft`` or ``bench/lfp_builtin.py --save DIR``):
    OMP_NUM_THREADS=1 python bench/lfp_closed_loop.py --lfp RUN/checkpoints/sft --json docs/results/lfp_closed_loop.json
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class ClosedLoopConfig:
    lfp: Path
    """A saved LFP directory."""
    conditions: tuple[str, ...] = ("viewpoint", "nominal")
    """Visual conditions to compare in (viewpoint: the LFP's training scene; nominal: the VLA's)."""
    episodes: int = 20
    """Episodes per task, condition and arm."""
    batch_size: int = 64
    """Environments stepped together."""
    seed: int = 0
    """Offsets episode seeds and VLA noise."""
    json: Path | None = None
    """Write the results here."""


def main(argv: list[str] | None = None) -> int:
    from vlasteer.config import parse
    from vlasteer.config import write_json

    cfg = parse(
        ClosedLoopConfig,
        argv if argv is not None else sys.argv[1:],
        prog="lfp_closed_loop.py",
        description=__doc__,
    )
    import torch

    torch.set_num_threads(1)
    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop import TabletopConfig
    from vlasteer.envs.tabletop import TabletopEnv
    from vlasteer.envs.tabletop.tasks import TRAIN_TASKS
    from vlasteer.language_policy import load
    from vlasteer.rollouts.language_sources import ClosedLoopLFP
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import run_episodes
    from vlasteer.vlas.builtin.policy import load_builtin_vla
    from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE

    vla = load_builtin_vla()
    lfp = load(cfg.lfp, device="cpu")
    rows = []
    t0 = time.perf_counter()
    for cond in cfg.conditions:
        specs = [
            EpisodeSpec(task=t, condition=cond, seed=TRAIN_SEED_SPACE + 70_000 + cfg.seed * 1000 + i)
            for t in TRAIN_TASKS
            for i in range(cfg.episodes)
        ]
        env = TabletopEnv(num_envs=min(cfg.batch_size, len(specs)), config=TabletopConfig())
        arms = {}
        for arm, source in (("base", TaskInstruction()), ("sft", ClosedLoopLFP(lfp))):
            arms[arm] = run_episodes(env, vla, source, specs, rng_seed=cfg.seed, progress=True)
        for task in TRAIN_TASKS:
            row = {"condition": cond, "task": task}
            for arm, results in arms.items():
                ok = [r for r in results if r.spec.task == task and r.ok]
                n, k = len(ok), sum(r.success for r in ok)
                p = k / n if n else math.nan
                row[arm] = p
                row[f"{arm}_se"] = math.sqrt(p * (1 - p) / n) if n else math.nan
                row[f"{arm}_n"] = n
                row[f"{arm}_errors"] = sum(1 for r in results if r.spec.task == task and not r.ok)
            row["example_prompts"] = next(r.prompts[:6] for r in arms["sft"] if r.spec.task == task)
            rows.append(row)
    seconds = time.perf_counter() - t0
    print("| condition | task | base VLA | VLA + pi^SFT |\n|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['condition']} | {r['task']} | {r['base']:.2f} ± {r['base_se']:.2f} | {r['sft']:.2f} ± {r['sft_se']:.2f} |"
        )
    print(f"{seconds:.0f} s")
    if cfg.json is not None:
        write_json(
            cfg.json,
            {
                "machine": "shared 2-core CPU (other engineers running), 1 torch thread",
                "config": cfg,
                "seconds": seconds,
                "rows": rows,
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
