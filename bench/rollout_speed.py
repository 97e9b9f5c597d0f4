"""Rollout engine speed: episodes/s at B = 1, 16, 64, 256, next to raw VLA-inference and env-step rates.

    OMP_NUM_THREADS=1 .venv/bin/python bench/rollout_speed.py --json docs/results/rollout_speed.json

For each batch size B the script measures, in the same process:
- the engine: ``run_episodes`` over ``episodes_per_slot * B`` episodes (at least ``min_episodes``) with the
  task instruction as prompt, counting env steps, observed rows and VLA rows;
- raw rates: ``vla.infer`` on B rows, ``env.step`` on B slots, ``env.observe`` of B slots, each alone,
  measured on mid-episode scenes (after the VLA has driven the slots for 6 chunks), since rendering
  cost depends on the scene.
The ideal time is the engine's work priced at the raw rates (steps x step time + VLA rows / B x infer
time + observed rows / B x observe time); the engine's overhead is wall time / ideal - 1 (target at
B = 64: <= 25 %). "steady" is the same ratio over the run up to the first VLA call with fewer than B
rows: after that the queue is empty and the last episodes drain in small batches, a property of a
finite workload (long failing episodes), not of the engine; "overhead" covers the whole run. On a shared machine that ratio is noisy (raw rates are measured just before and after
the run and averaged), so the script also reports the time spent inside env and VLA calls during the
run itself: "in-call" share, and wall / in-call - 1, the engine's own bookkeeping cost.

``--executors`` measures executor scaling instead: episodes/s of ``run_jobs`` on an evaluation-like
mix (``mix_tasks`` training tasks in the LFP's scene x {the VLA alone, the closed-loop built-in LFP} x
``mix_episodes``), in-process and with 1 and 2 workers of the process pool and of a local Ray, the
runs interleaved (``mix_repeats`` rounds) so load from other jobs falls on all of them, and checks
that every executor gave the in-process results. Worker start-up (spawn, imports, building the env,
loading the VLA and the LFP, which a pipeline stage pays once per worker) is timed apart, by a
warm-up of two 5-step episodes per worker before the timed run; rates are given without and with it.
``process-unsplit`` is the 2-worker pool cut as ``run_jobs`` cut batches before it asked the executor
for its workers: a batch under 256 episodes was one unit, so one worker ran it all.
That measurement's code is in the sibling ``rollout_speed_executors.py``, which ``main`` loads by path.

    OMP_NUM_THREADS=1 .venv/bin/python bench/rollout_speed.py --executors --json docs/results/executor_scaling.json

Backends: ``real`` = the built-in tabletop with the built-in VLA (the shipped checkpoint, or the same
network untrained when no checkpoint is there: the cost is the same); ``fake`` = the numpy fakes in
``vlasteer.testing.fakes``; ``auto`` = real when importable.
"""

from __future__ import annotations

import importlib.util
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.rollout import run_episodes


@dataclass(frozen=True)
class BenchConfig:
    batch_sizes: tuple[int, ...] = (1, 16, 64, 256)
    """Env slots B to measure."""
    episodes_per_slot: float = 4.0
    """Episodes per run = episodes_per_slot * B (at least min_episodes): refills are part of what is measured."""
    min_episodes: int = 16
    """Fewest episodes per run (small B)."""
    backend: str = "auto"
    """real (tabletop + built-in VLA), fake (vlasteer.testing.fakes), or auto (real when importable)."""
    checkpoint: str | None = None
    """Built-in VLA checkpoint; None = the shipped one, or an untrained network of the same shape if it is missing."""
    max_steps: int | None = None
    """Cut episodes off here (None = each task's own limit)."""
    raw_seconds: float = 4.0
    """Seconds spent measuring each raw rate."""
    json: str | None = None
    """Write the results here as JSON."""
    executors: bool = False
    """Measure executor scaling (1 vs 2 workers, process and Ray) on the evaluation-like mix instead."""
    mix_tasks: int = 4
    """--executors: training tasks in the mix."""
    mix_episodes: int = 8
    """--executors: episodes per (task, method)."""
    mix_batch: int = 16
    """--executors: env slots per worker."""
    mix_max_steps: int | None = 100
    """--executors: cut episodes off here (None: each task's own limit)."""
    mix_lfp: str | None = None
    """--executors: the LFP of the closed-loop method (None: an untrained built-in LFP, pi^Base's long lines)."""
    mix_repeats: int = 1
    """--executors: interleaved rounds over the executors."""
    mix_executors: tuple[str, ...] = ("process", "ray")
    """--executors: pooled backends to measure at 1 and 2 workers (in-process always runs)."""

    def __post_init__(self) -> None:
        if self.backend not in ("auto", "real", "fake"):
            raise ConfigError(f"backend must be auto, real or fake, got {self.backend!r}")
        if not self.batch_sizes or min(self.batch_sizes) < 1:
            raise ConfigError(f"batch_sizes must be positive, got {self.batch_sizes}")


class Timed:
    """Accumulates wall time and counts of the calls the engine makes into the env and the VLA."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.seconds = 0.0
        self.counts: dict[str, int] = {}
        self.log: list[tuple[str, float, float, int]] = []  # (name, start, end, rows)

    def call(self, name: str, rows: int, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            t1 = time.perf_counter()
            self.seconds += t1 - t0
            self.counts[name] = self.counts.get(name, 0) + rows
            self.log.append((name, t0, t1, rows))


class TimedEnv:
    def __init__(self, env, timer: Timed) -> None:
        self._env, self._t = env, timer

    def __getattr__(self, name):
        return getattr(self._env, name)

    @property
    def num_envs(self):
        return self._env.num_envs

    @property
    def action_dim(self):
        return self._env.action_dim

    def reset(self, specs, env_ids=None):
        return self._t.call("reset_rows", len(specs), self._env.reset, specs, env_ids)

    def step(self, actions):
        return self._t.call("steps", 1, self._env.step, actions)

    def observe(self, env_ids=None):
        n = self.num_envs if env_ids is None else len(env_ids)
        return self._t.call("observed_rows", n, self._env.observe, env_ids)

    def info(self, env_id):
        return self._env.info(env_id)

    def current_subtask(self, env_ids=None):
        return self._t.call("subtask_rows", len(env_ids or ()), self._env.current_subtask, env_ids)


class TimedVLA:
    def __init__(self, vla, timer: Timed) -> None:
        self._vla, self._t = vla, timer

    @property
    def metadata(self):
        return self._vla.metadata

    def infer(self, observations, prompts, noise_seeds=None):
        self._t.counts["vla_calls"] = self._t.counts.get("vla_calls", 0) + 1
        return self._t.call("vla_rows", len(prompts), self._vla.infer, observations, prompts, noise_seeds)


def make_backend(cfg: BenchConfig):
    """(make_env(B), vla, specs(n), description)."""
    want_real = cfg.backend in ("auto", "real")
    if want_real:
        try:
            from vlasteer.envs.tabletop import TASKS
            from vlasteer.envs.tabletop import TabletopConfig
            from vlasteer.envs.tabletop import TabletopEnv
        except ImportError as err:
            if cfg.backend == "real":
                raise ConfigError(f"the tabletop is not importable ({err}); use --backend fake") from err
        else:
            vla, which = _builtin_vla(cfg, TabletopEnv, TabletopConfig)
            train = [name for name, t in TASKS.items() if getattr(t, "split", "train") == "train"]

            def specs(n: int) -> list[EpisodeSpec]:
                return [EpisodeSpec(task=train[i % len(train)], seed=i) for i in range(n)]

            return (
                (lambda b: TabletopEnv(num_envs=b, config=TabletopConfig(image_size=64))),
                vla,
                specs,
                f"tabletop + {which}",
            )
    from vlasteer.testing.fakes import PointReachEnv
    from vlasteer.testing.fakes import PromptedPointVLA
    from vlasteer.testing.fakes import point_specs

    return (
        (lambda b: PointReachEnv(b, image_size=64)),
        PromptedPointVLA(),
        point_specs,
        "fake point env + fake VLA",
    )


def _builtin_vla(cfg: BenchConfig, TabletopEnv, TabletopConfig):
    from vlasteer.errors import VlasteerError
    from vlasteer.vlas.builtin import DEFAULT_CHECKPOINT
    from vlasteer.vlas.builtin import BuiltinVLA
    from vlasteer.vlas.builtin import load_builtin_vla

    try:
        vla = load_builtin_vla(cfg.checkpoint)
        path = Path(cfg.checkpoint) if cfg.checkpoint else DEFAULT_CHECKPOINT
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(path.stat().st_mtime))
        return vla, f"built-in VLA (checkpoint {path.name}, written {stamp})"
    except VlasteerError:
        if cfg.checkpoint is not None:
            raise
    from vlasteer.envs.tabletop import STATE_DIM
    from vlasteer.vlas.builtin.model import ModelConfig
    from vlasteer.vlas.builtin.model import VLANet

    net = VLANet(ModelConfig(state_dim=STATE_DIM, action_dim=TabletopEnv(num_envs=1).action_dim))
    return BuiltinVLA(net), "built-in VLA (untrained network, no checkpoint shipped yet)"


def _rate(fn, seconds: float) -> float:
    """Median seconds per call of ``fn`` over about ``seconds`` (after one warm-up call)."""
    fn()
    times = []
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(times) < 3:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def raw_rates(make_env, vla, specs, b: int, seconds: float) -> dict[str, float]:
    env = make_env(b)
    env.reset(specs(b))
    prompts = [env.info(i).instruction for i in range(b)]
    seeds = np.arange(b, dtype=np.int64)
    low, high = getattr(env, "action_bounds", (-1.0, 1.0))
    h = vla.metadata.replan_steps
    # Render costs depend on the scene (held objects, open doors): measure mid-episode, after the VLA
    # has driven every slot for a few chunks, as in a rollout.
    for _ in range(6):
        chunk = np.clip(vla.infer(env.observe(), prompts, noise_seeds=seeds), low, high)
        for k in range(h):
            env.step(chunk[:, k].astype(np.float32))
    obs = env.observe()
    infer_s = _rate(lambda: vla.infer(obs, prompts, noise_seeds=seeds), seconds)
    observe_s = _rate(lambda: env.observe(), seconds)
    rng = np.random.default_rng(0)
    counter = [0]

    def step():
        counter[0] += 1
        if counter[0] % 50 == 0:  # keep slots live: finished slots would make stepping look cheaper
            env.reset(specs(b))
        env.step(rng.uniform(low, high, (b, env.action_dim)).astype(np.float32))

    step_s = _rate(step, seconds)
    return {"infer_s": infer_s, "observe_s": observe_s, "step_s": step_s}


def bench_one(make_env, vla, specs, b: int, cfg: BenchConfig) -> dict[str, Any]:
    n = max(cfg.min_episodes, round(cfg.episodes_per_slot * b))
    timer = Timed()
    env = TimedEnv(make_env(b), timer)
    tvla = TimedVLA(vla, timer)
    run_episodes(
        env, tvla, TaskInstruction(), specs(min(b, n)), progress=False, max_steps=cfg.max_steps
    )  # warm-up
    timer.reset()
    # the machine is shared: price the work at raw rates measured just before and just after the run
    before = raw_rates(make_env, vla, specs, b, cfg.raw_seconds / 2)
    finished: list[float] = []
    t0 = time.perf_counter()
    results = run_episodes(
        env, tvla, TaskInstruction(), specs(n), progress=False, max_steps=cfg.max_steps,
        on_result=lambda r: finished.append(time.perf_counter()),
    )  # fmt: skip
    wall = time.perf_counter() - t0
    after = raw_rates(make_env, vla, specs, b, cfg.raw_seconds / 2)
    raw = {k: (before[k] + after[k]) / 2 for k in before}
    c = timer.counts
    ideal = (
        c.get("steps", 0) * raw["step_s"]
        + c.get("vla_rows", 0) / b * raw["infer_s"]
        + c.get("observed_rows", 0) / b * raw["observe_s"]
    )
    env_steps = sum(r.length for r in results)
    # Steady state: from the start to the first VLA call with fewer than B rows (the queue has run dry
    # and the last episodes drain in ever smaller batches: the tail of a finite run, not engine cost).
    partial = [start for name, start, _, rows in timer.log if name == "vla_rows" and rows < b]
    end = partial[0] if partial else t0 + wall
    window = [(name, rows) for name, _, stop, rows in timer.log if stop <= end]
    in_window = {k: sum(r for name, r in window if name == k) for k in ("steps", "vla_rows", "observed_rows")}
    ideal_steady = (
        in_window["steps"] * raw["step_s"]
        + in_window["vla_rows"] / b * raw["infer_s"]
        + in_window["observed_rows"] / b * raw["observe_s"]
    )
    steady_s = end - t0
    full_calls = [stop - start for name, start, stop, rows in timer.log if name == "vla_rows" and rows == b]
    time_by_call: dict[str, float] = {}
    for name, start, stop, _ in timer.log:
        if stop <= end:
            time_by_call[name] = time_by_call.get(name, 0.0) + (stop - start)
    steps_in_run = [stop - start for name, start, stop, _ in timer.log if name == "steps"]
    return {
        "B": b,
        "episodes": n,
        "errors": sum(not r.ok for r in results),
        "success": float(np.mean([r.success for r in results if r.ok])),
        "wall_s": wall,
        "episodes_per_s": n / wall,
        "env_steps_per_s": env_steps / wall,
        "vla_calls": c.get("vla_calls", 0),
        "mean_vla_batch": c.get("vla_rows", 0) / max(c.get("vla_calls", 1), 1),
        "raw_vla_rows_per_s": b / raw["infer_s"],
        "raw_env_steps_per_s": b / raw["step_s"],
        "raw_observed_rows_per_s": b / raw["observe_s"],
        "ideal_s": ideal,
        "overhead_vs_raw": wall / ideal - 1 if ideal else float("nan"),
        "steady_s": steady_s,
        "steady_episodes_per_s": sum(t <= end for t in finished) / steady_s if steady_s > 0 else float("nan"),
        "steady_overhead_vs_raw": steady_s / ideal_steady - 1 if ideal_steady else float("nan"),
        "in_call_share": timer.seconds / wall,
        "steady_seconds_in_calls": time_by_call,
        "raw_infer_ms": raw["infer_s"] * 1e3,
        "in_run_full_infer_ms": float(np.median(full_calls)) * 1e3 if full_calls else float("nan"),
        "raw_step_ms": raw["step_s"] * 1e3,
        "in_run_step_ms": float(np.median(steps_in_run)) * 1e3 if steps_in_run else float("nan"),
        "overhead_vs_in_call": wall / timer.seconds - 1 if timer.seconds else float("nan"),
    }


def _sibling(name: str) -> ModuleType:
    """A helper file next to this script, loaded by path (bench/ is scripts, not a package)."""
    path = Path(__file__).resolve().parent / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    cfg = parse(BenchConfig, argv, prog="rollout_speed.py", description=__doc__.split("\n")[0])
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    if cfg.executors:
        result = _sibling("rollout_speed_executors").executor_scaling(cfg)
        if cfg.json:
            note = f"shared: {os.cpu_count()} cores, other engineers' jobs running (load average {os.getloadavg()[0]:.1f} at the end)"
            machine = {"platform": platform.platform(), "python": sys.version.split()[0], "note": note}
            write_json(cfg.json, {"machine": machine, "config": cfg, **result})
            print(f"wrote {cfg.json}")
        return 0
    make_env, vla, specs, backend = make_backend(cfg)
    print(f"backend: {backend}")
    rows = []
    header = f"{'B':>4} {'episodes':>8} {'ep/s':>8} {'steps/s':>9} {'VLA batch':>9} {'raw VLA rows/s':>14} {'raw steps/s':>11} {'overhead':>8} {'steady':>7} {'in-call':>7} {'own cost':>8}"
    print(header)
    for b in cfg.batch_sizes:
        r = bench_one(make_env, vla, specs, b, cfg)
        rows.append(r)
        print(
            f"{b:>4} {r['episodes']:>8} {r['episodes_per_s']:>8.2f} {r['env_steps_per_s']:>9.0f} {r['mean_vla_batch']:>9.1f} "
            f"{r['raw_vla_rows_per_s']:>14.0f} {r['raw_env_steps_per_s']:>11.0f} {r['overhead_vs_raw']:>7.1%} {r['steady_overhead_vs_raw']:>7.1%} {r['in_call_share']:>7.1%} {r['overhead_vs_in_call']:>8.1%}",
            flush=True,
        )
    at64 = next((r for r in rows if r["B"] == 64), None)
    if at64 is not None:
        verdict = "meets" if at64["steady_overhead_vs_raw"] <= 0.25 else "misses"
        print(
            f"engine overhead at B=64 in steady state: {at64['steady_overhead_vs_raw']:.1%} vs raw rates "
            f"({verdict} the <= 25% target); whole run incl. the draining tail: {at64['overhead_vs_raw']:.1%}; "
            f"{at64['overhead_vs_in_call']:.1%} over the time inside env and VLA calls in the same run"
        )
    if cfg.json:
        write_json(
            cfg.json,
            {
                "backend": backend,
                "machine": {
                    "platform": platform.platform(),
                    "python": sys.version.split()[0],
                    "note": "shared: 2 cores, other engineers running",
                },
                "config": cfg,
                "rows": rows,
            },
        )
        print(f"wrote {cfg.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
