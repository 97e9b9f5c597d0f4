"""``vlasteer probe-vla``: how the built-in VLA behaves under each kind of prompt and scene.

    vlasteer probe-vla --episodes 50 --json docs/results/vla_probe.json

For every task it runs closed-loop episodes (receding horizon: h actions of each H-action chunk,
both read from the VLA's metadata) under these variants, on the same episode seeds for every
variant so that differences are paired:
  - ``nominal``: the nominal instruction in the VLA's own scene;
  - ``sood1`` .. ``sood4``: each paraphrase of the instruction, same scene;
  - ``oracle``: at each replan step, the subtask instruction the simulator says is under way;
  - each visual condition other than ``nominal`` (viewpoint, distractors, ...), nominal instruction.
It prints success rate +- standard error per task and variant and can write everything as JSON.
Episodes run on the rollout engine (``vlasteer.rollouts.rollout.run_episodes``); infrastructure faults are
excluded from the rates and counted.
Episode seeds start above the training seed space, so no probe episode was a training demo.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.rollouts.language_sources import OracleSubtasks
from vlasteer.rollouts.language_sources import TaskInstruction
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.vla import VLA
from vlasteer.vlas.builtin.train_config import TRAIN_SEED_SPACE


@dataclass(frozen=True)
class ProbeConfig:
    """Closed-loop probe of a built-in VLA checkpoint."""

    checkpoint: Path | None = None
    """Checkpoint to probe (default: the one shipped in the package)."""
    episodes: int = 50
    """Episodes per task and variant."""
    tasks: tuple[str, ...] = ()
    """Tasks to probe (default: every training task, then every Compose task)."""
    compose: bool = True
    """Also probe Compose tasks (never trained on) when ``tasks`` is empty, under ``compose_variants``."""
    compose_variants: tuple[str, ...] = ("nominal", "oracle")
    """Variants run on Compose tasks (the paraphrase/visual rows matter on training tasks)."""
    variants: tuple[str, ...] = ()
    """Variants to run (default all: nominal, each paraphrase, oracle, each visual condition)."""
    batch_size: int = 256
    """Environment slots stepped together."""
    seed: int = 0
    """Offsets the episode seeds and the VLA's sampling noise."""
    json: Path | None = None
    """Write the table and summary here as JSON."""
    threads: int = 1
    """torch CPU threads."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}")


@dataclass(frozen=True)
class Job:
    """One probe episode: an env spec plus how its prompts are chosen ("instruction" or "oracle")."""

    spec: EpisodeSpec
    variant: str
    prompting: str


def variant_names(task: Any, conditions: Sequence[str]) -> list[str]:
    return ["nominal", *sorted(task.paraphrases), "oracle", *[c for c in conditions if c != "nominal"]]


def make_jobs(
    task_names: Sequence[str],
    variants: Sequence[str] | None,
    episodes: int,
    seed: int,
    compose_variants: Sequence[str] | None = None,
) -> list[Job]:
    from vlasteer.envs.tabletop import CONDITIONS
    from vlasteer.envs.tabletop import TASKS

    jobs = []
    base = TRAIN_SEED_SPACE + seed * episodes
    for name in task_names:
        task = TASKS[name]
        valid = variant_names(task, list(CONDITIONS))
        chosen = variants or (compose_variants if task.split != "train" and compose_variants else valid)
        for v in chosen:
            check_name("variant", v, valid)
            for i in range(episodes):
                s = base + i
                if v == "nominal":
                    jobs.append(Job(EpisodeSpec(name, "nominal", s, "nominal"), v, "instruction"))
                elif v == "oracle":
                    jobs.append(Job(EpisodeSpec(name, "nominal", s, "nominal"), v, "oracle"))
                elif v in task.paraphrases:
                    jobs.append(Job(EpisodeSpec(name, "nominal", s, v), v, "instruction"))
                else:
                    jobs.append(Job(EpisodeSpec(name, v, s, "nominal"), v, "instruction"))
    return jobs


def probe(vla: VLA, cfg: ProbeConfig) -> dict[str, Any]:
    """Run every probe episode and return {"rows": [...], "summary": {...}}."""
    from vlasteer.envs.tabletop import TASKS
    from vlasteer.envs.tabletop import TabletopConfig
    from vlasteer.envs.tabletop import TabletopEnv

    if cfg.tasks:
        names = [check_name("task", n, TASKS) for n in cfg.tasks]
    else:
        names = [n for n, t in TASKS.items() if t.split == "train"]
        if cfg.compose:
            names += [n for n, t in TASKS.items() if t.split != "train"]
    jobs = make_jobs(names, list(cfg.variants) or None, cfg.episodes, cfg.seed, cfg.compose_variants)
    image_size = getattr(getattr(vla, "cfg", None), "image_size", 64)
    env = TabletopEnv(num_envs=min(cfg.batch_size, len(jobs)), config=TabletopConfig(image_size=image_size))
    outcomes = np.zeros(len(jobs), bool)
    errored = np.zeros(len(jobs), bool)
    start = time.time()
    for prompting, source in (("instruction", TaskInstruction()), ("oracle", OracleSubtasks())):
        idx = [i for i, j in enumerate(jobs) if j.prompting == prompting]
        if not idx:
            continue
        results = run_episodes(
            env, vla, source, [jobs[i].spec for i in idx], rng_seed=cfg.seed, progress=cfg.progress
        )
        for i, r in zip(idx, results, strict=True):
            outcomes[i] = r.success
            errored[i] = not r.ok

    rows = []
    for name in names:
        for v in dict.fromkeys(j.variant for j in jobs if j.spec.task == name):
            mask = np.array([j.spec.task == name and j.variant == v for j in jobs]) & ~errored
            n = int(mask.sum())
            if n == 0:
                continue
            k = int(outcomes[mask].sum())
            p = k / n
            rows.append(
                {
                    "task": name,
                    "split": TASKS[name].split,
                    "vla_subtask_data": bool(TASKS[name].vla_subtask_data),
                    "variant": v,
                    "episodes": n,
                    "successes": k,
                    "success_rate": p,
                    "stderr": float(np.sqrt(p * (1 - p) / n)),
                }
            )
    return {
        "rows": rows,
        "summary": summarize(rows),
        "errored_episodes": int(errored.sum()),
        "seconds": round(time.time() - start, 1),
    }


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Check the properties the paper needs of the VLA, on training tasks."""
    by = {(r["task"], r["variant"]): r["success_rate"] for r in rows}
    train = sorted({r["task"] for r in rows if r["split"] == "train"})
    out: dict[str, Any] = {"train_tasks": len(train)}
    nominal = {t: by[(t, "nominal")] for t in train if (t, "nominal") in by}
    out["nominal_in_30_80"] = sum(0.3 <= p <= 0.8 for p in nominal.values())
    out["mean_nominal"] = float(np.mean(list(nominal.values()))) if nominal else None
    oracle = [t for t in nominal if (t, "oracle") in by]
    out["oracle_better"] = sum(by[(t, "oracle")] > nominal[t] for t in oracle)
    out["oracle_compared"] = len(oracle)
    deltas = [by[(t, v)] - nominal[t] for (t, v) in by if t in nominal and v.startswith("sood")]
    out["paraphrase_up"] = sum(d > 0 for d in deltas)
    out["paraphrase_down"] = sum(d < 0 for d in deltas)
    out["paraphrase_same"] = sum(d == 0 for d in deltas)
    visual = sorted({v for (t, v) in by if v not in ("nominal", "oracle") and not v.startswith("sood")})
    out["visual"] = {}
    for v in visual:
        ts = [t for t in nominal if (t, v) in by]
        out["visual"][v] = {
            "mean": float(np.mean([by[(t, v)] for t in ts])) if ts else None,
            "lower_than_nominal": sum(by[(t, v)] < nominal[t] for t in ts),
            "compared": len(ts),
        }
    return out


def format_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table: one row per task, one column per variant, cells 'rate +- se'."""
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    cell = {(r["task"], r["variant"]): f"{r['success_rate']:.2f} ± {r['stderr']:.2f}" for r in rows}
    split = {r["task"]: r["split"] + ("" if r["vla_subtask_data"] else ", no subtask data") for r in rows}
    head = "| task | " + " | ".join(variants) + " |"
    lines = [head, "|" + "---|" * (len(variants) + 1)]
    for t in tasks:
        lines.append(f"| {t} ({split[t]}) | " + " | ".join(cell.get((t, v), "") for v in variants) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    cfg = parse(
        ProbeConfig,
        argv,
        prog="vlasteer probe-vla",
        description="Closed-loop success of the built-in VLA per task under nominal, paraphrased, "
        "oracle-subtask and visually perturbed conditions.",
    )
    from vlasteer.vlas.builtin.policy import load_builtin_vla

    torch.set_num_threads(cfg.threads)
    vla = load_builtin_vla(cfg.checkpoint, seed=cfg.seed)
    result = probe(vla, cfg)
    print(format_table(result["rows"]))
    s = result["summary"]
    print(
        f"\ntraining tasks: nominal in [0.3, 0.8] on {s['nominal_in_30_80']}/{s['train_tasks']} "
        f"(mean {s['mean_nominal']:.2f}); oracle > nominal on {s['oracle_better']}/{s['oracle_compared']}; "
        f"paraphrases up {s['paraphrase_up']}, down {s['paraphrase_down']}, same {s['paraphrase_same']}"
    )
    for v, d in s["visual"].items():
        print(f"  {v}: mean {d['mean']:.2f}, lower than nominal on {d['lower_than_nominal']}/{d['compared']}")
    if cfg.json:
        write_json(
            cfg.json,
            {
                "config": cfg,
                "checkpoint": str(cfg.checkpoint or "shipped"),
                **result,
            },
        )
        print(f"wrote {cfg.json}")
    return 0
