"""LIBERO speed on this machine: physics steps/s, two 256-pixel cameras, resets, builds; and the GPU-box cost.

    OMP_NUM_THREADS=1 python bench/libero_speed.py --json docs/results/libero_speed.json
    python bench/libero_speed.py --task task3 --condition visual_scene_viewpoint --steps 100

Measured on one ``LiberoVecEnv`` slot (B = 1; each slot is its own MuJoCo simulation in a Python
loop, so B slots in one process cost B times as much and parallelism comes from worker processes):

- ``build_s``: building the simulator for a new scene (first reset of a task/condition);
- ``reset_s``: a soft reset to a fixed initial state of an already built scene;
- ``step_ms``: one 20 Hz control step (OSC_POSE controller + MuJoCo physics), no rendering;
- ``observe_ms``: rendering the agent and wrist cameras at 256 x 256 (Mesa llvmpipe on CPU here);
- ``steps_per_s``: control steps per second with the rollout engine's pattern, one observe per
  5 steps (openpi replans every 5 on LIBERO), excluding the VLA.

It also prints the estimated cost of the paper's LIBERO protocol on a GPU box from these numbers,
the paper's 68 ms pi0.5 and 204 ms LFP latency per replan (``--vla-ms``, ``--lfp-ms``) and an
assumed mean episode length (``--episode-steps``); those lines are labelled ESTIMATE. Pass
``--render-ms`` to assume a GPU's EGL render time instead of this machine's software renderer. Random
actions in [-1, 1] exercise the controller as a policy would.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec


@dataclass(frozen=True)
class BenchConfig:
    task: str = "task0"
    """LIBERO-OOD task to time (task0: the busiest scene, 8 objects)."""
    condition: str = "libero10"
    """Visual condition."""
    steps: int = 60
    """Control steps per timing run."""
    repeats: int = 3
    """Timing runs; the table shows the best (the machine is shared), the JSON every run."""
    replan_steps: int = 5
    """Steps per observe, as openpi replans on LIBERO."""
    vla_ms: float = 68.0
    """pi0.5 latency per replan on a GPU, from the paper's inference-time table (for the estimate)."""
    lfp_ms: float = 204.0
    """Qwen3-VL-4B LFP latency per replan when steering (paper's table), for evaluation rollouts."""
    render_ms: float | None = None
    """Two-camera render time to assume on the GPU box (NVIDIA EGL); None = this machine's measured one."""
    episode_steps: int = 300
    """Mean control steps per episode for the estimate (LIBERO-10 successes take ~250-350; failures run 520)."""
    json: Path | None = None
    """Write the numbers here as JSON."""


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    cfg = parse(BenchConfig, argv, prog="libero_speed", description=__doc__.split("\n")[0])
    from vlasteer.envs.libero import make_env

    rng = np.random.default_rng(0)
    env = make_env(1)
    spec = EpisodeSpec(cfg.task, cfg.condition, seed=0)
    try:
        build_s = _timed(lambda: env.reset([spec]))
        resets = [
            _timed(lambda i=i: env.reset([EpisodeSpec(cfg.task, cfg.condition, seed=i)]))
            for i in range(cfg.repeats)
        ]

        def physics() -> None:
            for _ in range(cfg.steps):
                env.step(rng.uniform(-1, 1, (1, 7)))

        def observe() -> None:
            for _ in range(10):
                env.observe()

        def pattern() -> None:
            for t in range(cfg.steps):
                if t % cfg.replan_steps == 0:
                    env.observe()
                env.step(rng.uniform(-1, 1, (1, 7)))

        step_runs, obs_runs, pattern_runs = [], [], []
        for _ in range(cfg.repeats):
            env.reset([spec])
            step_runs.append(_timed(physics) / cfg.steps * 1000.0)
            obs_runs.append(_timed(observe) / 10 * 1000.0)
            env.reset([spec])
            pattern_runs.append(cfg.steps / _timed(pattern))
    finally:
        env.close()

    step_ms, observe_ms, steps_per_s = min(step_runs), min(obs_runs), max(pattern_runs)
    # Estimate for a GPU box: simulation per worker as measured here, plus the model calls per replan.
    render_s = (observe_ms if cfg.render_ms is None else cfg.render_ms) / 1000.0
    replans = cfg.episode_steps / cfg.replan_steps

    def episode_s(model_ms: float) -> float:
        per_replan = cfg.replan_steps * step_ms / 1000.0 + render_s + model_ms / 1000.0
        return replans * per_replan + 10 * step_ms / 1000.0 + statistics.median(resets)

    protocol = {}
    # search: 16 candidates x 25 rollouts + top 8 x 75 more = 1,000 per task, VLA only (language is fixed)
    # evaluation: 10,000 rollouts of the steered system (LFP + VLA at every replan)
    for name, rollouts, model_ms in (
        ("search_10_tasks_x_1000", 10 * 1000, cfg.vla_ms),
        ("evaluation_10000_steered", 10_000, cfg.vla_ms + cfg.lfp_ms),
    ):
        protocol[name] = {
            "rollouts": rollouts,
            "episode_s_per_worker": episode_s(model_ms),
            "worker_hours": rollouts * episode_s(model_ms) / 3600,
            # one unbatched server answers one request at a time: the floor on wall time
            "model_bound_hours_one_gpu": rollouts * replans * model_ms / 1000 / 3600,
        }
    result = {
        "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs (shared with other jobs)",
        "gl": os.environ.get("MUJOCO_GL"),
        "task": cfg.task,
        "condition": cfg.condition,
        "build_s": build_s,
        "reset_s": min(resets),
        "step_ms": step_ms,
        "observe_ms": observe_ms,
        "steps_per_s": steps_per_s,
        "runs": {
            "reset_s": resets,
            "step_ms": step_runs,
            "observe_ms": obs_runs,
            "steps_per_s": pattern_runs,
        },
        "estimate": {
            "assumptions": {
                "vla_ms_per_replan": cfg.vla_ms,
                "lfp_ms_per_replan": cfg.lfp_ms,
                "render_ms": render_s * 1000.0,
                "episode_steps": cfg.episode_steps,
                "replan_steps": cfg.replan_steps,
                "simulation": "as measured here, per worker process",
            },
            **protocol,
        },
    }
    rows = [
        ("build a scene", f"{build_s:.2f} s"),
        ("soft reset", f"{min(resets):.3f} s"),
        ("control step, no render", f"{step_ms:.1f} ms  ({1000.0 / step_ms:.0f} steps/s)"),
        ("observe: 2 cameras @256", f"{observe_ms:.1f} ms"),
        (f"steps/s, observe every {cfg.replan_steps}", f"{steps_per_s:.1f}"),
        *[
            (
                f"ESTIMATE {name}",
                f"{p['episode_s_per_worker']:.0f} s/episode, {p['worker_hours']:.0f} worker-hours, "
                f">= {p['model_bound_hours_one_gpu']:.1f} h of model time on one GPU",
            )
            for name, p in protocol.items()
        ],
    ]
    width = max(len(r[0]) for r in rows)
    print(f"LIBERO {cfg.task}/{cfg.condition}, B=1, MUJOCO_GL={result['gl']}, best of {cfg.repeats}")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    if cfg.json:
        write_json(cfg.json, result)
        print(f"wrote {cfg.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
