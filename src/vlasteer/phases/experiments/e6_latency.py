"""E6, latency per replan step: the VLA alone, and steered by the run's π^RFT synchronously and asynchronously."""

from __future__ import annotations

import math
import time

from vlasteer.environment import EpisodeSpec
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_seed
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table

E6_CONFIGS = {"vla_only": "VLA only", "sync": "steered sync", "async": "steered async"}


def experiment_e6(run: RunDir) -> Experiment:
    """Latency per replan step and success: the VLA alone, and steered by the run's π^RFT (sync, async)."""
    from vlasteer.deploy.latency import measure
    from vlasteer.deploy.lfp_process import LFPProcess
    from vlasteer.deploy.steering import SteerConfig
    from vlasteer.deploy.steering import make_gate
    from vlasteer.envs.tabletop import CONTROL_HZ
    from vlasteer.phases import factories
    from vlasteer.phases.presets import usable_cores
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import run_episodes

    c, e = run.config, run.config.evaluate
    tasks = c.exp.tasks
    first = stage_seed("evaluate", c.seed, c.seed_block) + 40_000

    def specs_for(rep: int) -> list[EpisodeSpec]:
        return [
            EpisodeSpec(
                tasks[i % len(tasks)], c.exp.condition, first + 1000 * rep + i, e.latency.perturbation
            )
            for i in range(e.latency.episodes)
        ]

    env = run.env_factory(min(c.batch_size, e.latency.episodes))()
    vla = run.vla_factory()()
    policy = factories.lfp(str(require(run.checkpoint("rft"), "rft")), c.device)
    # NR with the run's head: ψ is computed at o_0 (its cost is in the first step) and every episode steers
    gate = make_gate(
        SteerConfig(variant="NR"), policy, factories.head(str(require(run.head_path, "fit-head")))
    )
    # the async arm's LFP in a process of its own on 2+ cores, so its Python does not hold up the VLA loop's
    where = e.latency.async_lfp
    if where == "auto":  # a GPU LFP stays in this process: a second copy would double its memory
        on_cpu = str(getattr(policy, "device", "cpu")).startswith("cpu")
        where = "process" if usable_cores() >= 2 and on_cpu else "thread"
    lfps = {"rft": policy}
    if where == "process":
        lfps["rft_process"] = LFPProcess(run.checkpoint("rft"), c.device)
    try:
        # warm-up: the first torch calls are slow and would bias whichever arm ran first
        warm = specs_for(99)[: env.num_envs]
        run_episodes(env, vla, TaskInstruction(), warm, rng_seed=c.seed, max_steps=10, progress=False)
        for lfp in lfps.values():
            lfp.generate(env.observe(), [s.task for s in warm])
        period = vla.metadata.replan_steps / CONTROL_HZ
        t0 = time.perf_counter()
        rows = measure(
            env,
            vla,
            [("vla_only", None), ("sync", "rft"), ("async", "rft_process" if where == "process" else "rft")],
            specs_for,
            regimes=e.latency.regimes,
            repeats=e.latency.repeats,
            period_s=period,
            seed=c.seed,
            lfp=lfps,
            gate=gate,
            max_steps=e.latency.max_steps,
            progress=c.progress,
        )
        seconds = time.perf_counter() - t0
    finally:
        if "rft_process" in lfps:
            lfps["rft_process"].close()

    def ms(value: float) -> float | None:
        return float(value) if math.isfinite(value) else None

    series = []
    for r in rows:
        steered = r["arm"] != "vla_only"
        series.append(
            {
                "config": E6_CONFIGS[r["arm"]],
                "mode": r["regime"],
                "regime": r["regime"],
                "vla_ms": ms(r["vla_ms"]),
                "lfp_ms": ms(r["lfp_ms_critical_path"]) if steered else None,
                "lfp_ms_off_path": ms(r.get("lfp_ms_off_path", math.nan)),
                "staleness_replans": ms(r.get("staleness_replans", math.nan)),
                "env_ms": ms(r["env_ms"]),
                "robot_clock_wait_ms": ms(r["robot_clock_wait_ms"]),
                "total_ms": ms(r["total_ms"]),
                "replan_hz": ms(r["replan_hz"]),
                "hz_vs_vla_only": ms(r["hz_vs_vla_only"]),
                "hz_vs_vla_only_range": [ms(r["hz_vs_vla_only_min"]), ms(r["hz_vs_vla_only_max"])],
                "repeats": int(r["repeats"]),
                "replan_rounds": int(r["replan_rounds"]),
                "successes": round(r["success"] * r["episodes"]) if r["episodes"] else 0,
                "n": int(r["episodes"]),
                "errors": int(r["errors"]),
            }
        )

    def opt(value: float | None, se: float = 0.0) -> Cell | str:
        return "—" if value is None else Cell(value, se, 0)

    tables = []
    for regime in e.latency.regimes:
        tables.append(
            Table(
                f"Per replan step, {regime} regime"
                + (f" (each replan round ≥ {period * 1e3:.0f} ms)" if regime == "paced" else ""),
                (
                    "config",
                    "VLA ms",
                    "LFP ms (critical path)",
                    "total ms",
                    "replan Hz",
                    "LFP ms (off path)",
                    "staleness",
                ),
                tuple(
                    (
                        r["config"],
                        opt(r["vla_ms"]),
                        opt(r["lfp_ms"]),
                        opt(r["total_ms"]),
                        opt(r["replan_hz"]),
                        opt(r["lfp_ms_off_path"]),
                        opt(r["staleness_replans"]),
                    )
                    for r in series
                    if r["regime"] == regime
                ),
                percent=False,
            )
        )
        tables.append(
            Table(
                f"Success, {regime} regime",
                ("config", "success"),
                tuple(
                    (r["config"], Cell.success_rate(r["successes"], r["n"]))
                    for r in series
                    if r["regime"] == regime
                ),
            )
        )
    capped = f", each capped at {e.latency.max_steps} control steps" if e.latency.max_steps else ""
    notes = [
        f"{e.latency.episodes} episodes per (config, regime, repeat){capped}, training tasks in turn, scene "
        f"{c.exp.condition!r} (the LFP's training scene), instruction {e.latency.perturbation!r}; one batch of "
        f"{env.num_envs} environments, so one replan round is one batched VLA (and LFP) call.",
        "Steered configs run the run's π^RFT with its improvement head as an NR gate (ψ computed at o_0, every "
        "episode steers), so the LFP is on every replan step: sync waits for ℓ_t, async (vlasteer.deploy.steering.AsyncLFP) "
        "never waits (its generate time is 'off path'; staleness = replan steps between the observation an ℓ "
        "was computed from and its use). The async LFP ran "
        + (
            "in a process of its own (vlasteer.deploy.lfp_process; evaluate.latency.async_lfp)."
            if where == "process"
            else "in a worker thread of this process (evaluate.latency.async_lfp)."
        ),
        "total ms = wall time per replan round, everything included (VLA, LFP on the path, environment, clock "
        "waits); replan Hz = rounds per second. paced: every round takes at least h / CONTROL_HZ, as on a robot.",
        f"Measured on this run's machine ({c.device} LFP, built-in VLA) in {seconds:.0f} s; timings are medians "
        f"over {e.latency.repeats} interleaved run(s) per arm (new seeds each; success pools them), so load from "
        "other processes shows up in them less.",
    ]
    return Experiment(
        "E6",
        "Inference latency per replan step: VLA only, steered synchronous and asynchronous",
        tables=tuple(tables),
        series={"latency": series, "paced_period_ms": period * 1e3},
        notes=tuple(notes),
    )
