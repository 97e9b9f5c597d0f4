"""Benchmark E6: latency per replan step and success, for VLA-only, synchronous and asynchronous steering.

The built-in VLA on the built-in tabletop. The LFP is a stand-in that replays the simulator's oracle
subtask (the observation carries it, see ``OracleView``) after a sleep of ``--latencies`` ms, so the
effect of LFP latency is visible and the language itself is the best a perfect LFP could say. The
built-in LFP has no shipped checkpoint yet (``vlasteer sft`` trains one); ``--lfp DIR`` adds a sync and
an async arm with a saved one (its real latency and language). ``--qwen-tiny`` adds a sync and an async
arm with the Qwen3-VL LFP (``vlasteer.lfps.qwen3vl``) loaded from a tiny randomly initialised checkpoint
(``vlasteer.testing_qwen.make_tiny_qwen3vl``): the real transformers generate and processor path, with
language that means nothing, so those arms measure latency and rate, not steering quality.
Every steered arm uses NR (always steer): the gate runs once per episode and is not what is measured.

Two regimes, because asynchrony only means something against a clock:

- ``free``: the loop runs as fast as the CPU allows. Gives the paper's table: VLA ms, LFP ms on the
  critical path, total ms per replan step, replan Hz (replan rounds per second of wall time).
- ``paced``: every replan round takes at least ``h / CONTROL_HZ`` s (250 ms: a robot executes the 5
  actions of a chunk at 20 Hz), as on hardware. The async LFP's ℓ is then as stale as it would be on
  a robot, so its success is the one that matters for deployment.

Usage:
    OMP_NUM_THREADS=1 python bench/steering_latency.py --json docs/results/steering_latency.json
    OMP_NUM_THREADS=1 python bench/steering_latency.py --qwen-tiny --latencies --tasks 2 --episodes 4 --batch-size 2 --repeats 2 --json docs/results/steering_latency_qwen.json
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LatencyConfig:
    latencies: tuple[float, ...] = (0.0, 50.0, 200.0)
    """Injected LFP latencies (ms per generate call)."""
    episodes: int = 42
    """Episodes per arm and repeat (spread over the training tasks)."""
    tasks: int | None = None
    """Use only the first this many training tasks (None: all of them)."""
    batch_size: int = 14
    """Environments stepped together (one batched VLA and LFP call per replan round)."""
    perturbation: str = "sood2"
    """Semantic perturbation of the instruction (paraphrases leave room for steering to help)."""
    condition: str = "nominal"
    """Visual condition."""
    repeats: int = 3
    """Runs of every arm (new seeds each; arms interleaved, order reversed on odd repeats): timings are
    medians, success is pooled."""
    regimes: tuple[str, ...] = ("free", "paced")
    """free: as fast as the CPU goes; paced: each replan round takes at least h / CONTROL_HZ seconds."""
    seed: int = 0
    """Offsets episode seeds and VLA noise."""
    lfp: str | None = None
    """A saved LFP directory (e.g. from ``vlasteer sft``): adds sync and async arms with its real latency
    (its language, not the oracle's)."""
    qwen_tiny: bool = False
    """Add sync and async arms with the Qwen3-VL LFP on a tiny random checkpoint (latency path only)."""
    qwen_dir: str | None = None
    """Where to write the tiny Qwen3-VL checkpoint (None: a temporary directory, removed afterwards)."""
    json: str | None = None
    """Write the results here."""

    def __post_init__(self) -> None:
        from vlasteer.errors import ConfigError

        if self.episodes < 1 or self.batch_size < 1 or self.repeats < 1:
            raise ConfigError("episodes, batch_size and repeats must each be at least 1")
        if self.tasks is not None and self.tasks < 1:
            raise ConfigError(f"tasks must be at least 1 (or omitted for all), got {self.tasks}")
        if self.qwen_dir is not None and not self.qwen_tiny:
            raise ConfigError("qwen_dir is only used with --qwen-tiny; add it or drop --qwen-dir")


class OracleView:
    """A ``VecEnv`` wrapper whose observations also carry ``oracle_subtask`` (B,) str for the stand-in LFP."""

    def __init__(self, env) -> None:
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def num_envs(self) -> int:
        return self.env.num_envs

    @property
    def action_dim(self) -> int:
        return self.env.action_dim

    def reset(self, specs, env_ids=None) -> None:
        self.env.reset(specs, env_ids)

    def step(self, actions):
        return self.env.step(actions)

    def info(self, env_id):
        return self.env.info(env_id)

    def current_subtask(self, env_ids=None):
        return self.env.current_subtask(env_ids)

    def observe(self, env_ids=None):
        obs = dict(self.env.observe(env_ids))
        obs["oracle_subtask"] = np.array(self.env.current_subtask(env_ids))
        return obs


class OracleReplayLFP:
    """The stand-in LFP: sleeps ``latency_ms`` per call, then says the oracle subtask of each observation."""

    def __init__(self, latency_ms: float) -> None:
        self.latency_s = latency_ms / 1e3

    def generate(self, observations, tasks: Sequence[str]) -> list[str]:
        if self.latency_s:
            time.sleep(self.latency_s)
        return [str(s) for s in observations["oracle_subtask"]]


class PacedVLA:
    """The VLA, with each call held until ``period_s`` has passed since the previous one (a robot's clock).

    It counts calls (one per batched replan round) and the time spent waiting for the clock, so the
    table can report the VLA's own time and the rounds per second.
    """

    def __init__(self, vla, period_s: float = 0.0) -> None:
        self.vla = vla
        self.period_s = period_s
        self._last: float | None = None
        self.calls = 0
        self.wait_ms: list[float] = []

    def reset_counts(self) -> None:
        self._last, self.calls, self.wait_ms = None, 0, []

    @property
    def metadata(self):
        return self.vla.metadata

    def infer(self, observations, prompts, noise_seeds=None):
        if self._last is not None:
            wait = self._last + self.period_s - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
                self.wait_ms.append(wait * 1e3)
        self._last = time.perf_counter()
        self.calls += 1
        return self.vla.infer(observations, prompts, noise_seeds)


def _mean(xs) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else math.nan


REAL_LFP_LABELS = {"lfp": "real LFP", "qwen_tiny": "tiny Qwen3-VL"}
"""``lfp_latency_ms`` values that name a real LFP instead of an injected stand-in latency."""


def run_arm(
    env, vla, arm: str, latency: float | str | None, specs, seed: int, lfp=None, max_steps: int | None = None
) -> dict:
    """One arm over ``specs``; a string ``latency`` names a real LFP instead of the stand-in.

    ``lfp`` is that LFP, or a mapping from such names ("lfp", "qwen_tiny") to LFPs.
    ``max_steps`` caps every episode (None: the environment's own limit).
    """
    from vlasteer.language_sources import TaskInstruction
    from vlasteer.rollout import run_episodes
    from vlasteer.steer import AsyncLFP
    from vlasteer.steer import SteerConfig
    from vlasteer.steer import always_steer
    from vlasteer.steer import steered_source

    if arm == "vla_only":
        source = TaskInstruction()
    else:
        source = steered_source(
            SteerConfig(variant="NR", mode=arm, fallback=False),
            _real_lfp(lfp, latency) if isinstance(latency, str) else OracleReplayLFP(latency or 0.0),
            always_steer,
        )
    vla.reset_counts()
    t0 = time.perf_counter()
    try:
        results = run_episodes(env, vla, source, specs, rng_seed=seed, max_steps=max_steps, progress=False)
    finally:
        if arm != "vla_only":
            source.close()
    wall = time.perf_counter() - t0
    ok = [r for r in results if r.ok]
    n, k = len(ok), sum(r.success for r in ok)
    p = k / n if n else math.nan
    # one batched replan round = one VLA call; every running episode replans once per round
    wait = sum(vla.wait_ms) / max(1, vla.calls)
    row = {
        "arm": arm,
        "lfp_latency_ms": latency,
        "episodes": n,
        "errors": len(results) - n,
        "success": p,
        "success_se": math.sqrt(p * (1 - p) / n) if n else math.nan,
        "mean_success_length": _mean([r.length for r in ok if r.success]),
        "vla_ms": _mean([x for r in ok for x in r.vla_ms]) - wait,
        "robot_clock_wait_ms": wait,
        "lfp_ms_critical_path": _mean([x for r in ok for x in r.lfp_ms]),
        "env_ms": _mean([x for r in ok for x in r.env_ms]),
        "wall_s": wall,
        "replan_rounds": vla.calls,
    }
    # total: wall time per replan round, everything included (VLA, LFP on the path, env, clock waits)
    row["total_ms"] = wall * 1e3 / max(1, vla.calls)
    row["replan_hz"] = vla.calls / wall if wall else math.nan
    if arm == "async":
        inner = source.inner.source
        assert isinstance(inner, AsyncLFP)
        row["lfp_ms_off_path"] = _mean(inner.generate_ms)
        row["staleness_replans"] = _mean(inner.staleness)
        row["first_steps_on_instruction"] = sum(r.prompts[0] == r.instruction for r in ok)
    return row


def _real_lfp(lfp, name: str):
    if isinstance(lfp, dict):
        if name not in lfp:
            raise KeyError(f"no LFP loaded for arm {name!r} (loaded: {sorted(lfp)})")
        return lfp[name]
    if lfp is None:
        raise ValueError(f"arm {name!r} needs a real LFP; pass lfp=")
    return lfp


def load_tiny_qwen_lfp(directory):
    """Write a tiny random Qwen3-VL checkpoint to ``directory`` and load it through ``Qwen3VLLFP``."""
    from vlasteer.lfps.qwen3vl import Qwen3VLLFP
    from vlasteer.lfps.qwen3vl import Qwen3VLLFPConfig
    from vlasteer.testing_qwen import make_tiny_qwen3vl

    path = make_tiny_qwen3vl(directory)
    return Qwen3VLLFP(Qwen3VLLFPConfig(model=str(path), device="cpu", local_files_only=True))


def _aggregate(regime: str, arm: str, latency: float | str | None, reps: list[dict]) -> dict:
    """Timings: median over repeats (and the range of the Hz ratio); success: pooled over repeats."""
    n = sum(r["episodes"] for r in reps)
    k = sum(round(r["success"] * r["episodes"]) for r in reps)
    p = k / n if n else math.nan
    row = {"regime": regime, "arm": arm, "lfp_latency_ms": latency, "repeats": len(reps), "episodes": n}
    row["errors"] = sum(r["errors"] for r in reps)
    row["success"] = p
    row["success_se"] = math.sqrt(p * (1 - p) / n) if n else math.nan
    for key in reps[0]:
        if key not in row and isinstance(reps[0][key], (int, float)) and reps[0][key] is not None:
            row[key] = float(np.median([r[key] for r in reps]))
    row["hz_vs_vla_only_min"] = min(r["hz_vs_vla_only"] for r in reps)
    row["hz_vs_vla_only_max"] = max(r["hz_vs_vla_only"] for r in reps)
    row["per_repeat"] = reps
    return row


def main(argv: list[str] | None = None) -> int:
    from vlasteer.config import parse
    from vlasteer.config import write_json

    cfg = parse(
        LatencyConfig,
        argv if argv is not None else sys.argv[1:],
        prog="steering_latency.py",
        description=__doc__,
    )
    import torch

    torch.set_num_threads(1)
    import contextlib
    import tempfile

    from tqdm.auto import tqdm

    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop import CONTROL_HZ
    from vlasteer.envs.tabletop import TRAIN_TASKS
    from vlasteer.envs.tabletop import TabletopConfig
    from vlasteer.envs.tabletop import TabletopEnv
    from vlasteer.language_sources import TaskInstruction
    from vlasteer.rollout import run_episodes
    from vlasteer.vlas.builtin.policy import load_builtin_vla
    from vlasteer.vlas.builtin.train import TRAIN_SEED_SPACE

    vla = load_builtin_vla()

    tasks = TRAIN_TASKS[: cfg.tasks] if cfg.tasks is not None else TRAIN_TASKS

    def specs_for(rep: int) -> list:
        # every repeat runs new seeds, so success pools over repeats as independent episodes
        return [
            EpisodeSpec(
                task=tasks[i % len(tasks)],
                condition=cfg.condition,
                perturbation=cfg.perturbation,
                seed=TRAIN_SEED_SPACE + 80_000 + cfg.seed * 10_000 + rep * 1000 + i,
            )
            for i in range(cfg.episodes)
        ]

    env = OracleView(TabletopEnv(num_envs=min(cfg.batch_size, cfg.episodes), config=TabletopConfig()))
    # warm-up: the first torch calls are slow and would bias whichever arm ran first
    run_episodes(env, vla, TaskInstruction(), specs_for(99)[: env.num_envs], rng_seed=999, progress=False)
    arms = [("vla_only", None)] + [(m, lat) for lat in cfg.latencies for m in ("sync", "async")]
    real_lfp: dict = {}
    if cfg.lfp is not None:
        from vlasteer.language_policy import load

        real_lfp["lfp"] = load(cfg.lfp, device="cpu")
        arms += [("sync", "lfp"), ("async", "lfp")]
    scratch = contextlib.ExitStack()
    if cfg.qwen_tiny:
        qwen_dir = cfg.qwen_dir or scratch.enter_context(tempfile.TemporaryDirectory(prefix="tiny-qwen3vl-"))
        real_lfp["qwen_tiny"] = load_tiny_qwen_lfp(qwen_dir)
        # one call first: transformers' first generate builds caches and would bias the first qwen arm
        warm_obs = env.observe()
        real_lfp["qwen_tiny"].generate(warm_obs, [s.task for s in specs_for(99)[: env.num_envs]])
        arms += [("sync", "qwen_tiny"), ("async", "qwen_tiny")]
    period = vla.metadata.replan_steps / CONTROL_HZ
    runs: dict[tuple, list[dict]] = {}
    bar = tqdm(total=len(arms) * len(cfg.regimes) * cfg.repeats, desc="E6 arms", unit="arm")
    t0 = time.perf_counter()
    for regime in cfg.regimes:
        runner = PacedVLA(vla, 0.0 if regime == "free" else period)
        for rep in range(cfg.repeats):
            # arms interleaved within a repeat: load from other processes drifts over minutes
            order = arms if rep % 2 == 0 else arms[:1] + arms[:0:-1]
            base_hz = None
            for arm, latency in order:
                run = run_arm(env, runner, arm, latency, specs_for(rep), cfg.seed + rep, real_lfp)
                if arm == "vla_only":
                    base_hz = run["replan_hz"]
                run["hz_vs_vla_only"] = run["replan_hz"] / base_hz
                runs.setdefault((regime, arm, latency), []).append(run)
                bar.set_postfix(regime=regime, rep=rep, arm=arm, latency=latency)
                bar.update(1)
    bar.close()
    scratch.close()
    rows = [_aggregate(regime, arm, latency, reps) for (regime, arm, latency), reps in runs.items()]
    for regime in cfg.regimes:
        print(
            f"\nregime: {regime}"
            + (f" (each replan round >= {period * 1e3:.0f} ms)" if regime == "paced" else "")
        )
        print(
            "| arm | LFP latency | VLA ms | LFP ms (path) | total ms | replan Hz | Hz vs VLA-only | success ± s.e. | staleness |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            if r["regime"] != regime:
                continue
            lat = r["lfp_latency_ms"]
            lat = (
                "-"
                if lat is None
                else REAL_LFP_LABELS.get(lat, lat)
                if isinstance(lat, str)
                else f"{lat:.0f} ms"
            )
            stale = f"{r['staleness_replans']:.1f}" if "staleness_replans" in r else "-"
            print(
                f"| {r['arm']} | {lat} | {r['vla_ms']:.1f} | {r['lfp_ms_critical_path']:.1f} | {r['total_ms']:.1f} | "
                f"{r['replan_hz']:.1f} | {r['hz_vs_vla_only']:.2f} ({r['hz_vs_vla_only_min']:.2f}-{r['hz_vs_vla_only_max']:.2f}) | "
                f"{r['success']:.3f} ± {r['success_se']:.3f} | {stale} |"
            )
    seconds = time.perf_counter() - t0
    print(f"{seconds:.0f} s")
    if cfg.json is not None:
        write_json(
            cfg.json,
            {
                "experiment": "E6",
                "machine": "shared 2-core CPU (other engineers running), 1 torch thread",
                "lfp": "OracleReplayLFP: the simulator's oracle subtask after an injected sleep (built-in LFP has no shipped checkpoint)"
                + (f"; arms with lfp_latency_ms='lfp' use the saved LFP {cfg.lfp}" if cfg.lfp else "")
                + (
                    "; arms with lfp_latency_ms='qwen_tiny' use Qwen3VLLFP (default Qwen3VLLFPConfig, cpu, fp32) "
                    "on make_tiny_qwen3vl's randomly initialised checkpoint: its success measures nothing "
                    "about steering quality"
                    if cfg.qwen_tiny
                    else ""
                ),
                "vla": "built-in VLA (shipped checkpoint)",
                "paced_period_ms": period * 1e3,
                "config": cfg,
                "seconds": seconds,
                "rows": rows,
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
