"""E6's measuring core: latency per replan step and success of VLA-only, synchronous and asynchronous steering.

Used by ``bench/steering_latency.py`` (the benchmark, with stand-in and real LFPs; its options are
``LatencyBenchConfig``) and by ``vlasteer evaluate`` (E6 for the run's own π^RFT and improvement head, ``RUN/metrics/E6.json``).

An *arm* is one way of choosing the VLA's prompt: ``vla_only`` (the task instruction), ``sync`` (each
replan step waits for the LFP's ℓ_t, the paper) or ``async`` (``vlasteer.deploy.steering.AsyncLFP``: the LFP runs
beside the loop and a replan step never waits for it). Every steered arm runs the NR variant (always
steer): the gate runs once per episode, and is timed within the first step, but is not what is measured.

Two regimes, because asynchrony only means something against a clock:

- ``free``: the loop runs as fast as the CPU allows. Gives the paper's table: VLA ms, LFP ms on the
  critical path, total ms per replan step, replan Hz (replan rounds per second of wall time);
- ``paced``: every replan round takes at least ``period_s`` (``h / CONTROL_HZ`` = 250 ms: a robot
  executes the 5 actions of a chunk at 20 Hz), as on hardware. The async LFP's ℓ is then as stale as it
  would be on a robot, so its success is the one that matters for deployment.

Timings: one batched replan round is one VLA call; ``total_ms`` is wall time per round, everything
included (VLA, LFP on the path, environment, clock waits), ``vla_ms`` the VLA's own time per round.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlasteer.errors import ConfigError

ARMS = ("vla_only", "sync", "async")

REAL_LFP_LABELS = {
    "lfp": "real LFP",
    "lfp_process": "real LFP, own process",
    "qwen_tiny": "tiny Qwen3-VL",
    "rft": "run's π^RFT",
    "rft_process": "run's π^RFT, own process",
}
"""``lfp_latency_ms`` values that name a real LFP instead of an injected stand-in latency."""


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


@dataclass(frozen=True)
class LatencyBenchConfig:
    """``bench/steering_latency.py``'s options: the arms, LFP latencies, regimes and episodes it measures."""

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
        if self.episodes < 1 or self.batch_size < 1 or self.repeats < 1:
            raise ConfigError("episodes, batch_size and repeats must each be at least 1")
        if self.tasks is not None and self.tasks < 1:
            raise ConfigError(f"tasks must be at least 1 (or omitted for all), got {self.tasks}")
        if self.qwen_dir is not None and not self.qwen_tiny:
            raise ConfigError("qwen_dir is only used with --qwen-tiny; add it or drop --qwen-dir")


def _mean(xs) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else math.nan


def real_lfp(lfp: Any, name: str) -> Any:
    """The real LFP arm ``name`` runs: ``lfp[name]`` from a dict of loaded LFPs, or ``lfp`` itself."""
    if isinstance(lfp, dict):
        if name not in lfp:
            raise KeyError(f"no LFP loaded for arm {name!r} (loaded: {sorted(lfp)})")
        return lfp[name]
    if lfp is None:
        raise ValueError(f"arm {name!r} needs a real LFP; pass lfp=")
    return lfp


def run_arm(
    env,
    vla: PacedVLA,
    arm: str,
    latency: float | str | None,
    specs,
    seed: int,
    lfp=None,
    max_steps: int | None = None,
    gate: Callable | None = None,
) -> dict:
    """One arm over ``specs``; a string ``latency`` names a real LFP instead of the stand-in.

    ``lfp`` is that LFP, or a mapping from such names ("lfp", "qwen_tiny", "rft") to LFPs. ``gate`` is
    the o_0 gate of the steered arms (default: always steer without computing ψ; pass an NR
    ``ImprovementGate`` to include the improvement head's cost). ``max_steps`` caps every episode
    (None: the environment's own limit).
    """
    from vlasteer.deploy.steering import AsyncLFP
    from vlasteer.deploy.steering import SteerConfig
    from vlasteer.deploy.steering import always_steer
    from vlasteer.deploy.steering import steered_source
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import run_episodes

    if arm not in ARMS:
        raise ValueError(f"unknown arm {arm!r}; choose one of {', '.join(ARMS)}")
    if arm == "vla_only":
        source = TaskInstruction()
    else:
        source = steered_source(
            SteerConfig(variant="NR", mode=arm, fallback=False),
            real_lfp(lfp, latency) if isinstance(latency, str) else OracleReplayLFP(latency or 0.0),
            gate or always_steer,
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
        inner = source.inner
        assert isinstance(inner, AsyncLFP)
        row["lfp_ms_off_path"] = _mean(inner.generate_ms)
        row["staleness_replans"] = _mean(inner.staleness)
        row["first_steps_on_instruction"] = sum(r.prompts[0] == r.instruction for r in ok)
    return row


def aggregate(regime: str, arm: str, latency: float | str | None, reps: list[dict]) -> dict:
    """Timings: median over repeats (and the range of the Hz ratio); success: pooled over repeats."""
    n = sum(r["episodes"] for r in reps)
    k = sum(round(r["success"] * r["episodes"]) for r in reps if r["episodes"])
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


def measure(
    env,
    vla,
    arms: Sequence[tuple[str, float | str | None]],
    specs_for: Callable[[int], Sequence[Any]],
    *,
    regimes: Sequence[str] = ("free", "paced"),
    repeats: int = 1,
    period_s: float,
    seed: int = 0,
    lfp: Mapping[str, Any] | None = None,
    gate: Callable | None = None,
    max_steps: int | None = None,
    progress: bool = True,
) -> list[dict]:
    """Every arm in every regime, ``repeats`` times; one aggregated row per (regime, arm, latency).

    ``arms`` lists (arm, latency) with ``("vla_only", None)`` first: each run's ``hz_vs_vla_only`` is
    against the VLA-only run of the same regime and repeat. ``specs_for(rep)`` gives the episodes of a
    repeat (new seeds each, so success pools over repeats). Within a repeat arms are interleaved, in
    reverse order on odd repeats, because load from other processes drifts over minutes.
    """
    from tqdm.auto import tqdm

    if not arms or arms[0][0] != "vla_only":
        raise ValueError("arms must start with ('vla_only', None): the other arms' Hz ratios refer to it")
    for regime in regimes:
        if regime not in ("free", "paced"):
            raise ValueError(f"unknown regime {regime!r}; choose free or paced")
    lfp = dict(lfp or {})
    runs: dict[tuple, list[dict]] = {}
    bar = tqdm(total=len(arms) * len(regimes) * repeats, desc="E6 arms", unit="arm", disable=not progress)
    for regime in regimes:
        runner = PacedVLA(vla, 0.0 if regime == "free" else period_s)
        for rep in range(repeats):
            order = list(arms) if rep % 2 == 0 else [arms[0], *arms[:0:-1]]
            base_hz = None
            for arm, latency in order:
                run = run_arm(env, runner, arm, latency, specs_for(rep), seed + rep, lfp, max_steps, gate)
                if arm == "vla_only":
                    base_hz = run["replan_hz"]
                run["hz_vs_vla_only"] = run["replan_hz"] / base_hz
                runs.setdefault((regime, arm, latency), []).append(run)
                bar.set_postfix(regime=regime, rep=rep, arm=arm, latency=latency)
                bar.update(1)
    bar.close()
    return [aggregate(regime, arm, latency, reps) for (regime, arm, latency), reps in runs.items()]


def latency_label(latency: float | str | None) -> str:
    if latency is None:
        return "-"
    if isinstance(latency, str):
        return REAL_LFP_LABELS.get(latency, latency)
    return f"{latency:.0f} ms"


def markdown(rows: Sequence[Mapping[str, Any]], regime: str) -> str:
    """The rows of one regime as the bench's markdown table."""
    lines = [
        "| arm | LFP latency | VLA ms | LFP ms (path) | total ms | replan Hz | Hz vs VLA-only | success ± s.e. | staleness |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r["regime"] != regime:
            continue
        stale = f"{r['staleness_replans']:.1f}" if "staleness_replans" in r else "-"
        lines.append(
            f"| {r['arm']} | {latency_label(r['lfp_latency_ms'])} | {r['vla_ms']:.1f} | "
            f"{r['lfp_ms_critical_path']:.1f} | {r['total_ms']:.1f} | {r['replan_hz']:.1f} | "
            f"{r['hz_vs_vla_only']:.2f} ({r['hz_vs_vla_only_min']:.2f}-{r['hz_vs_vla_only_max']:.2f}) | "
            f"{r['success']:.3f} ± {r['success_se']:.3f} | {stale} |"
        )
    return "\n".join(lines)
