"""Tabletop speed: env-steps/s at B = 1, 64, 256 with and without rendering, and rendered observations/s.

    python bench/env_speed.py --json docs/results/env_speed.json
    python bench/env_speed.py --batch-sizes 1 64 256 1024 --seconds 2

"steps" is ``env.step`` alone on random in-bounds actions (no rendering). "steps+render/5" renders
both cameras every 5 steps, as the rollout engine does at replan steps; "steps+render/1" renders
every step. "obs/s" counts rendered observations (agent and wrist image of one slot) per second.
Each number is the best of ``--repeats`` runs (the JSON also has the median and every run); in
brackets, the same rate per second of this process's CPU time, which is what one free core would
do when other jobs share the machine.
Targets: >= 20,000 env-steps/s at B = 256 without rendering; >= 2,000 rendered observations/s.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import CONDITIONS
from vlasteer.envs.tabletop import TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv


@dataclass(frozen=True)
class BenchConfig:
    batch_sizes: tuple[int, ...] = (1, 64, 256)
    """Numbers of env slots to time."""
    seconds: float = 1.0
    """Minimum wall time per measurement."""
    image_size: int = 64
    repeats: int = 3
    """Measure each number this many times; the table shows the best (the machine is shared), the JSON all."""
    json: Path | None = None
    """Write the table here as JSON."""


def _rate(fn, items_per_call: int, seconds: float) -> tuple[float, float]:
    """(items per wall-clock second, items per second of this process's CPU time)."""
    fn()  # warm-up
    calls, start, cpu = 0, time.perf_counter(), time.process_time()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return calls * items_per_call / elapsed, calls * items_per_call / (time.process_time() - cpu)


def bench(config: BenchConfig) -> list[dict]:
    tasks, conds = list(TASKS), list(CONDITIONS)
    rows = []
    for B in config.batch_sizes:
        specs = [
            EpisodeSpec(task=tasks[i % len(tasks)], condition=conds[i % len(conds)], seed=i) for i in range(B)
        ]
        # Long episodes so no slot finishes (finished slots would skip physics and flatter the numbers).
        env = TabletopEnv(B, TabletopConfig(image_size=config.image_size, max_steps_scale=1e6))
        env.reset(specs)
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, size=(64, B, 3)).astype(np.float32)
        counter = [0]

        def step(render_every: int = 0, env=env, actions=actions, counter=counter) -> None:
            for _ in range(max(render_every, 1)):
                env.step(actions[counter[0] % 64])
                counter[0] += 1
            if render_every:
                env.observe()

        measures = {
            "steps_per_s": (step, B),
            "steps_per_s_render_every_5": (lambda: step(5), 5 * B),
            "steps_per_s_render_every_1": (lambda: step(1), B),
            "observations_per_s": (env.observe, B),
        }
        row: dict = {"batch_size": B}
        for name, (fn, items) in measures.items():
            runs = [_rate(fn, items, config.seconds) for _ in range(config.repeats)]
            wall = [r[0] for r in runs]
            cpu = [r[1] for r in runs]
            row[name] = max(wall)
            row[name + "_median"] = float(np.median(wall))
            row[name + "_all"] = wall
            # Other jobs share the cores: CPU-time rates say what one free core would do.
            row[name + "_per_cpu_s"] = max(cpu)
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    config = parse(BenchConfig, argv, prog="bench/env_speed.py", description=__doc__.split("\n\n")[0])
    load_before = os.getloadavg()
    rows = bench(config)
    keys = ("steps_per_s", "steps_per_s_render_every_5", "steps_per_s_render_every_1", "observations_per_s")
    print("wall clock (per CPU-second of this process in brackets)")
    print(f"{'B':>5} {'steps/s':>22} {'steps+render/5':>20} {'steps+render/1':>20} {'obs/s':>18}")
    for r in rows:
        cells = [f"{r[k]:,.0f} ({r[k + '_per_cpu_s']:,.0f})" for k in keys]
        print(f"{r['batch_size']:>5} {cells[0]:>22} {cells[1]:>20} {cells[2]:>20} {cells[3]:>18}")
    if config.json:
        write_json(
            config.json,
            {
                "benchmark": "tabletop env speed",
                "image_size": config.image_size,
                "machine": {
                    "platform": platform.platform(),
                    "processor": platform.processor(),
                    "cpu_count": os.cpu_count(),
                    "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                    "load_average_1_5_15min_before": list(load_before),
                    "load_average_1_5_15min_after": list(os.getloadavg()),
                    "note": "shared machine: 2 cores, other jobs running",
                },
                "targets": {"steps_per_s_at_256": 20000, "observations_per_s": 2000},
                "rows": rows,
            },
        )
        print(f"wrote {config.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
