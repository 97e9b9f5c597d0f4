"""Benchmark E6: latency per replan step and success, for VLA-only, synchronous and asynchronous steering.

The built-in VLA on the built-in tabletop. The LFP is a stand-in that replays the simulator's oracle
subtask (the observation carries it, see ``OracleView``) after a sleep of ``--latencies`` ms, so the
effect of LFP latency is visible and the language itself is the best a perfect LFP could say. The
built-in LFP has no shipped checkpoint yet (``vlasteer sft`` trains one); ``--lfp DIR`` adds a sync and
two async arms with a saved one (its real latency and language): the async LFP in a worker thread
(``lfp``) and in a process of its own (``lfp_process``, ``vlasteer.deploy.lfp_process``). ``--qwen-tiny`` adds a sync and an async
arm with the Qwen3-VL LFP (``vlasteer.lfps.qwen3vl``) loaded from a tiny randomly initialised checkpoint
(``vlasteer.testing.tiny_qwen.make_tiny_qwen3vl``): the real transformers generate and processor path, with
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

import sys
import time

# the measuring core and this benchmark's config live in the package (``vlasteer evaluate`` writes E6 with it)
from vlasteer.deploy.latency import LatencyBenchConfig
from vlasteer.deploy.latency import OracleView
from vlasteer.deploy.latency import markdown
from vlasteer.deploy.latency import measure
from vlasteer.testing.tiny_qwen import load_tiny_qwen_lfp


def main(argv: list[str] | None = None) -> int:
    from vlasteer.config import parse
    from vlasteer.config import write_json

    cfg = parse(
        LatencyBenchConfig,
        argv if argv is not None else sys.argv[1:],
        prog="steering_latency.py",
        description=__doc__,
    )
    import torch

    torch.set_num_threads(1)
    import contextlib
    import tempfile

    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop import CONTROL_HZ
    from vlasteer.envs.tabletop import TRAIN_TASKS
    from vlasteer.envs.tabletop import TabletopConfig
    from vlasteer.envs.tabletop import TabletopEnv
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout import run_episodes
    from vlasteer.vlas.builtin.policy import load_builtin_vla
    from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE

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
    scratch = contextlib.ExitStack()
    if cfg.lfp is not None:
        from vlasteer.deploy.lfp_process import LFPProcess
        from vlasteer.language_policy import load

        real_lfp["lfp"] = load(cfg.lfp, device="cpu")
        # the async arm twice: the LFP in a worker thread of this process, and in a process of its own
        real_lfp["lfp_process"] = scratch.enter_context(LFPProcess(cfg.lfp))
        arms += [("sync", "lfp"), ("async", "lfp"), ("async", "lfp_process")]
    if cfg.qwen_tiny:
        qwen_dir = cfg.qwen_dir or scratch.enter_context(tempfile.TemporaryDirectory(prefix="tiny-qwen3vl-"))
        real_lfp["qwen_tiny"] = load_tiny_qwen_lfp(qwen_dir)
        # one call first: transformers' first generate builds caches and would bias the first qwen arm
        warm_obs = env.observe()
        real_lfp["qwen_tiny"].generate(warm_obs, [s.task for s in specs_for(99)[: env.num_envs]])
        arms += [("sync", "qwen_tiny"), ("async", "qwen_tiny")]
    period = vla.metadata.replan_steps / CONTROL_HZ
    t0 = time.perf_counter()
    rows = measure(
        env,
        vla,
        arms,
        specs_for,
        regimes=cfg.regimes,
        repeats=cfg.repeats,
        period_s=period,
        seed=cfg.seed,
        lfp=real_lfp,
    )
    scratch.close()
    for regime in cfg.regimes:
        print(
            f"\nregime: {regime}"
            + (f" (each replan round >= {period * 1e3:.0f} ms)" if regime == "paced" else "")
        )
        print(markdown(rows, regime))
    seconds = time.perf_counter() - t0
    print(f"{seconds:.0f} s")
    if cfg.json is not None:
        write_json(
            cfg.json,
            {
                "experiment": "E6",
                "machine": "shared 2-core CPU (other engineers running), 1 torch thread",
                "lfp": "OracleReplayLFP: the simulator's oracle subtask after an injected sleep (built-in LFP has no shipped checkpoint)"
                + (
                    f"; arms with lfp_latency_ms='lfp' use the saved LFP {cfg.lfp} in this process, "
                    "'lfp_process' the same LFP in a process of its own"
                    if cfg.lfp
                    else ""
                )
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
