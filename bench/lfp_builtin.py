"""Benchmark: the built-in LFP learning oracle narration of tabletop episodes on CPU.

Builds a narrated dataset the way narration does (the scripted expert drives each training task in
the LFP's training scene; at every replan step, h = 5, the frame is labelled with the simulator's
subtask under way, the oracle narrator's contract), trains the built-in LFP with the
``builtin-sft`` preset through the shared SFT loop, then measures on held-out seeds:

- training wall time, steps and loss;
- exact-match rate of the greedy line against the oracle subtask, overall and per task, on the
  training tasks and (``--compose``) on the Compose tasks, which the LFP never saw;
- generate and features latency per call at batch 1 and batch 32.

Usage:
    OMP_NUM_THREADS=1 python bench/lfp_builtin.py --json docs/results/lfp_builtin.json
    OMP_NUM_THREADS=1 python bench/lfp_builtin.py --copy --json docs/results/lfp_builtin_copy.json
    OMP_NUM_THREADS=1 python bench/lfp_builtin.py --episodes-per-task 4 --epochs 1   # smoke run
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class BenchConfig:
    episodes_per_task: int = 24
    """Training episodes per training task."""
    heldout_per_task: int = 6
    """Held-out episodes per task (other seeds) for the exact-match score."""
    conditions: tuple[str, ...] = ("viewpoint",)
    """Visual conditions of the episodes (viewpoint: the LFP's training scene); each gets the full count."""
    replan_steps: int = 5
    """Label every h-th frame, as the LFP is queried at every replan step."""
    epochs: int | None = None
    """Override the preset's epochs."""
    compose: bool = True
    """Also score Compose tasks (unseen combinations of learned behaviours; never trained on)."""
    copy: bool = False
    """Built-in LFP with its experimental pointer-generator copy mechanism (--copy)."""
    save: Path | None = None
    """Save the trained LFP here."""
    threads: int = 1
    """torch threads."""
    json: Path | None = None
    """Write the results here."""


def collect(tasks, seeds, conditions, h: int):
    """Oracle-narrated rows of every (task, seed) in each condition -> (dataset, task name per row)."""
    from vlasteer.language_dataset import LanguageDataset

    if isinstance(conditions, str):
        conditions = (conditions,)
    parts = [_collect(tasks, seeds, c, h) for c in conditions]
    return LanguageDataset.concat([p[0] for p in parts]), [n for p in parts for n in p[1]]


def _collect(tasks, seeds, condition: str, h: int):
    from vlasteer.environment import EpisodeSpec
    from vlasteer.envs.tabletop.env import TabletopEnv
    from vlasteer.envs.tabletop.expert import ScriptedExpert

    specs = [EpisodeSpec(task=t, condition=condition, seed=int(s)) for t in tasks for s in seeds]
    env = TabletopEnv(len(specs))
    env.reset(specs)
    expert = ScriptedExpert(noise=0.3, seed=0)
    instr = [env.info(i).instruction for i in range(len(specs))]
    rows: dict[str, list] = {"agent_image": [], "wrist_image": [], "task": [], "target": [], "name": []}
    t = 0
    T = max(env.info(i).max_steps for i in range(len(specs)))
    while t < T and not env.done.all():
        if t % h == 0:
            ids = np.nonzero(~env.done)[0]
            obs = env.observe(ids)
            sub = env.current_subtask(ids)
            rows["agent_image"].append(obs["agent_image"])
            rows["wrist_image"].append(obs["wrist_image"])
            rows["task"] += [instr[i] for i in ids]
            rows["target"] += list(sub)
            rows["name"] += [specs[i].task for i in ids]
        env.step(expert.act(env))
        t += 1
    from vlasteer.language_dataset import LanguageDataset

    ds = LanguageDataset(
        np.concatenate(rows["agent_image"]), np.concatenate(rows["wrist_image"]), rows["task"], rows["target"]
    )
    return ds, rows["name"]


def timed(fn, repeats: int = 5) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e3


def main(argv: list[str] | None = None) -> int:
    from vlasteer.config import parse
    from vlasteer.config import write_json

    cfg = parse(
        BenchConfig, argv if argv is not None else sys.argv[1:], prog="lfp_builtin.py", description=__doc__
    )
    import torch

    torch.set_num_threads(cfg.threads)
    from vlasteer.envs.tabletop.tasks import TRAIN_TASKS
    from vlasteer.lfp_train_config import TRAIN_PRESETS
    from vlasteer.lfps.builtin import BuiltinLFP
    from vlasteer.lfps.builtin_config import BuiltinLFPConfig

    t0 = time.perf_counter()
    train, _ = collect(TRAIN_TASKS, range(cfg.episodes_per_task), cfg.conditions, cfg.replan_steps)
    test, test_names = collect(
        TRAIN_TASKS, range(10_000, 10_000 + cfg.heldout_per_task), cfg.conditions, cfg.replan_steps
    )
    collect_s = time.perf_counter() - t0
    preset = TRAIN_PRESETS["builtin-sft"]
    if cfg.epochs is not None:
        preset = dataclasses.replace(preset, epochs=cfg.epochs)
    lfp = BuiltinLFP(BuiltinLFPConfig(copy=cfg.copy, output_vocabulary="full" if cfg.copy else "trained"))
    t0 = time.perf_counter()
    summary = lfp.train(train, preset)
    train_s = time.perf_counter() - t0

    if cfg.save is not None:
        lfp.save(cfg.save)

    def score(ds, names, tasks):
        said = []
        for s in range(0, len(ds), 256):
            idx = np.arange(s, min(s + 256, len(ds)))
            said += lfp.generate(ds.observations(idx), [ds.task[i] for i in idx])
        hit = np.array([a == b.lower() for a, b in zip(said, ds.target, strict=True)])
        per = {n: float(hit[[i for i, m in enumerate(names) if m == n]].mean()) for n in tasks}
        return said, hit, per

    said, hit, per_task = score(test, test_names, TRAIN_TASKS)
    compose = {}
    if cfg.compose:
        from vlasteer.envs.tabletop.tasks import COMPOSE_TASKS

        cds, cnames = collect(
            COMPOSE_TASKS, range(20_000, 20_000 + cfg.heldout_per_task), cfg.conditions, cfg.replan_steps
        )
        csaid, chit, cper = score(cds, cnames, COMPOSE_TASKS)
        compose = {
            "compose_rows": len(cds),
            "compose_exact_match": float(chit.mean()),
            "compose_exact_match_per_task": cper,
            "compose_examples": [
                {"task": cds.task[i], "oracle": cds.target[i], "lfp": csaid[i]}
                for i in range(0, len(cds), max(1, len(cds) // 12))
            ],
        }
    latency = {}
    for b in (1, 32):
        idx = np.arange(b) % len(test)
        obs, tasks = test.observations(idx), [test.task[i] for i in idx]
        latency[f"generate_b{b}_ms"] = timed(lambda obs=obs, tasks=tasks: lfp.generate(obs, tasks))
        latency[f"features_b{b}_ms"] = timed(lambda obs=obs, tasks=tasks: lfp.features(obs, tasks))
    distinct = sorted(set(train.target))
    result = {
        "machine": f"shared 2-core CPU (other engineers running), torch threads = {cfg.threads}",
        "config": cfg,
        "train_config": preset,
        "train_rows": len(train),
        "heldout_rows": len(test),
        "distinct_targets": len(distinct),
        "collect_seconds": collect_s,
        "train_seconds": train_s,
        "steps": summary.steps,
        "loss_first": summary.first_loss,
        "loss_last10_mean": float(np.mean(summary.losses[-10:])),
        "heldout_exact_match": float(hit.mean()),
        "heldout_exact_match_per_task": per_task,
        **latency,
        **compose,
        "examples": [
            {"task": test.task[i], "oracle": test.target[i], "lfp": said[i]}
            for i in range(0, len(test), max(1, len(test) // 8))
        ],
    }
    print(f"rows train/held-out: {len(train)}/{len(test)}  distinct targets: {len(distinct)}")
    print(
        f"collect {collect_s:.1f}s  train {train_s:.1f}s  ({summary.steps} steps)  "
        f"loss {summary.first_loss:.3f} -> {result['loss_last10_mean']:.3f}"
    )
    print(f"held-out exact match: {hit.mean():.3f}")
    print("| task | exact match |\n|---|---|")
    for n, v in per_task.items():
        print(f"| {n} | {v:.3f} |")
    if compose:
        print(f"Compose (never trained on) exact match: {compose['compose_exact_match']:.3f}")
        for n, v in compose["compose_exact_match_per_task"].items():
            print(f"| {n} | {v:.3f} |")
    print("| call | ms |\n|---|---|")
    for k, v in latency.items():
        print(f"| {k} | {v:.1f} |")
    if cfg.json is not None:
        write_json(cfg.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
