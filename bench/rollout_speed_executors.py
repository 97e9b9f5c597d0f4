"""``rollout_speed.py --executors``: executor scaling on an evaluation-like mix (a helper, not a script).

``executor_scaling`` times ``run_jobs`` on the mix of ``mix_jobs`` in-process and with 1 and 2
workers of each pooled executor, ``Unsplit`` is the 2-worker pool cut as the old single-unit split,
and ``unit_cpu_seconds`` prices the 2-worker split's units in CPU time. What is measured and why is
in the docstring of the sibling ``rollout_speed.py``, which holds ``BenchConfig`` and loads this file
by path (bench/ is scripts, not a package).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING
from typing import Any

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.rollouts.language_sources import TaskInstruction

if TYPE_CHECKING:
    from rollout_speed import BenchConfig


def mix_jobs(cfg: BenchConfig, lfp_path: str) -> list:
    """The evaluation-like mix: per training task, the VLA alone and the closed-loop LFP, on shared seeds."""
    from functools import partial

    from vlasteer.envs.registry import get_benchmark
    from vlasteer.envs.tabletop.tasks import TRAIN_TASKS
    from vlasteer.phases.factories import builtin_vla
    from vlasteer.phases.factories import closed_loop
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.rollout_config import RolloutConfig

    env = get_benchmark("tabletop").env_factory(cfg.mix_batch)
    rollout = RolloutConfig(max_steps=cfg.mix_max_steps, progress=False)
    methods = {"vla": TaskInstruction, "lfp": partial(closed_loop, lfp_path)}
    jobs = []
    for task in TRAIN_TASKS[: cfg.mix_tasks]:
        specs = tuple(EpisodeSpec(task=task, condition="viewpoint", seed=s) for s in range(cfg.mix_episodes))
        for name, source in methods.items():
            jobs.append(
                Job(f"{name}/{task}", env, partial(builtin_vla, None), source, specs, rollout=rollout)
            )
    return jobs


class Unsplit:
    """A pool that ``run_jobs`` sees as one worker: the split it made before it asked (one unit per 256 episodes)."""

    workers = 1

    def __init__(self, inner) -> None:
        self.inner = inner

    def imap(self, jobs):
        return self.inner.imap(jobs)

    def map(self, jobs):
        return self.inner.map(jobs)

    def shutdown(self) -> None:
        self.inner.shutdown()


def unit_cpu_seconds(jobs, workers: int) -> list[float]:
    """CPU seconds of each unit ``run_jobs`` cuts for ``workers`` workers, each run in this process.

    CPU time does not depend on what else the machine runs, so this measures how evenly the split
    shares the work out even on a loaded machine: with one unit per worker, the best wall-time
    speed-up over one worker is sum / max of these.
    """
    from vlasteer.rollouts.executor import InProcessExecutor
    from vlasteer.rollouts.executor import run_job
    from vlasteer.rollouts.packing import run_jobs

    class Timed(InProcessExecutor):
        def __init__(self) -> None:
            self.workers = workers
            self.seconds: list[float] = []

        def imap(self, units):
            for unit in units:
                t0 = time.process_time()
                out = run_job(unit)
                self.seconds.append(time.process_time() - t0)
                yield len(self.seconds) - 1, out

    ex = Timed()
    run_jobs(ex, jobs, progress=False)
    return ex.seconds


def executor_scaling(cfg: BenchConfig) -> dict[str, Any]:
    import tempfile

    from vlasteer.rollouts.executor import make_executor
    from vlasteer.rollouts.packing import run_jobs
    from vlasteer.rollouts.rollout_config import RolloutConfig

    with tempfile.TemporaryDirectory() as tmp:
        lfp_path = cfg.mix_lfp
        if lfp_path is None:
            from vlasteer.lfps.builtin import BuiltinLFP

            lfp_path = str(BuiltinLFP().save(Path(tmp) / "lfp_base"))
        jobs = mix_jobs(cfg, lfp_path)
        episodes = sum(len(j.specs) for j in jobs)
        kinds = [("inprocess", 1)] + [(k, w) for k in cfg.mix_executors for w in (1, 2)]
        if "process" in cfg.mix_executors:
            kinds.append(("process-unsplit", 2))
        walls: dict[str, list[float]] = {f"{k}-{w}": [] for k, w in kinds}
        starts: dict[str, list[float]] = {f"{k}-{w}": [] for k, w in kinds}
        short = RolloutConfig(max_steps=5, progress=False)
        warm = [
            dataclasses.replace(j, name=f"warm/{j.name}", specs=j.specs[:1], rollout=short) for j in jobs[:2]
        ]
        reference = None
        identical = True
        for _ in range(cfg.mix_repeats):
            for kind, workers in kinds:
                t0 = time.perf_counter()  # a local Ray starts in make_executor: part of start-up
                if kind == "inprocess":
                    ex = make_executor("inprocess")
                elif kind == "process":
                    ex = make_executor("process", max_workers=workers)
                elif kind == "process-unsplit":
                    ex = Unsplit(make_executor("process", max_workers=workers))
                else:
                    ex = make_executor("ray", num_cpus=workers)
                try:
                    # start-up: every worker builds the env, loads the VLA and the LFP (a stage pays this once)
                    ex.map(warm * workers)
                    t1 = time.perf_counter()
                    got = run_jobs(ex, jobs, progress=False)
                    wall = time.perf_counter() - t1
                finally:
                    if kind != "inprocess":
                        ex.shutdown()
                walls[f"{kind}-{workers}"].append(wall)
                starts[f"{kind}-{workers}"].append(t1 - t0)
                outcome = [[(r.spec, r.success, r.length, r.prompts, r.error) for r in rs] for rs in got]
                reference = reference if reference is not None else outcome
                identical &= outcome == reference
                print(
                    f"{kind:>9} x{workers}: {episodes / wall:6.2f} episodes/s ({wall:6.1f} s after {t1 - t0:5.1f} s of start-up)",
                    flush=True,
                )
        units = unit_cpu_seconds(jobs, 2)
        print(
            f"CPU seconds of the 2-worker split's units, each run in-process: {[round(u, 1) for u in units]}"
            f" (best 2-worker speed-up {sum(units) / max(units):.2f}x; the old split: one unit, 1.00x)",
            flush=True,
        )
    rates = {k: episodes / statistics.median(v) for k, v in walls.items()}
    cold = {
        k: episodes / statistics.median([w + s for w, s in zip(walls[k], starts[k], strict=True)])
        for k in walls
    }
    scaling = {k: rates[f"{k}-2"] / rates[f"{k}-1"] for k in cfg.mix_executors}
    scaling_cold = {k: cold[f"{k}-2"] / cold[f"{k}-1"] for k in cfg.mix_executors}
    if "process-unsplit-2" in rates:
        scaling["process-unsplit"] = rates["process-unsplit-2"] / rates["process-1"]
        scaling_cold["process-unsplit"] = cold["process-unsplit-2"] / cold["process-1"]
    for k, v in scaling.items():
        print(
            f"{k}: 2 workers / 1 worker = {v:.2f}x episodes/s warm, {scaling_cold[k]:.2f}x with start-up (target >= 1.6x)"
        )
    print(f"every executor gave the in-process results: {identical}")
    return {
        "episodes": episodes,
        "lfp": cfg.mix_lfp or "untrained built-in LFP",
        "wall_s": walls,
        "start_up_s": starts,
        "episodes_per_s": rates,
        "episodes_per_s_with_start_up": cold,
        "two_over_one_worker": scaling,
        "two_over_one_worker_with_start_up": scaling_cold,
        "identical_results": identical,
        "unit_cpu_s_two_workers": units,
        "best_two_worker_speedup_from_unit_cpu": sum(units) / max(units),
        "success": float(np.mean([e[1] for rs in reference for e in rs])),
    }
