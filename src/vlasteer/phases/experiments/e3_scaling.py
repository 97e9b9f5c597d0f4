"""E3, data scaling: π^RFT against π^VLA-SFT fine-tuned on s successful ℓ* rollouts, s in ``evaluate.scaling.sizes``.

For each size s both methods learn from the same episodes: the first s successful rollouts of each
(task, context) in D_RFT (``vlasteer rft`` keeps them in collection order, so the sets are nested):

- π^RFT_s: the LFP fine-tuned from π^SFT on those episodes' D_RFT rows, with the run's ``rft.train``
  hyperparameters. When s is K' (``rft.rollouts``) the run's own π^RFT is that model and is reused;
- π^VLA-SFT_s: the built-in VLA fine-tuned by flow-matching behaviour cloning on the same episodes
  (``phases/vla_sft.py``); when s is K' the run's own π^VLA-SFT (E1's) is reused.

Training length is a fixed number of epochs, not a fixed number of steps: each subset gets the optimiser
steps of the full-data model scaled by its share of the data (rows for RFT, control-step samples for
VLA-SFT), so every size makes the same number of passes over its data and a small set is not
overfitted more than a large one. (The full-data models' own steps come from ``rft.train`` and
``vla_sft.steps``.)

Evaluation is closed-loop, on identical episode seeds for every method and size, in three settings:
``nominal`` (the LFP's training scene ``exp.condition``, nominal instruction), ``visual`` (the held-out
condition ``evaluate.scaling.visual``, nominal instruction) and ``semantic`` (the training scene with
the paraphrase ``evaluate.scaling.semantic``), on every training task. π^RFT_s runs ungated (it always
steers): the improvement head was fitted to the run's π^RFT features, not to π^RFT_s's, and E3 measures
what the data buys, not the gate. Checkpoints go to ``RUN/checkpoints/scaling/``; a rerun reuses them
and the stored episodes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from vlasteer.environment import EpisodeSpec
from vlasteer.errors import ConfigError
from vlasteer.methods import label
from vlasteer.phases.experiments.common import cell
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_seed
from vlasteer.results import Cell
from vlasteer.results import Episodes
from vlasteer.results import Experiment
from vlasteer.results import Table

SEED_OFFSET = 30_000
"""E3's episode seeds start this far into the evaluate block (E1 uses the start, E5 +20 000)."""


def methods(run: RunDir) -> list[str]:
    """E3's methods: RFT always; VLA-SFT only for the built-in VLA (pi0.5's is openpi fine-tuning)."""
    return ["rft", "vla_sft"] if getattr(run.config, "vla", "builtin") == "builtin" else ["rft"]


def settings(run: RunDir) -> dict[str, tuple[str, str]]:
    """Setting name -> (condition, perturbation)."""
    e, scene = run.config.evaluate, run.config.exp.condition
    return {
        "nominal": (scene, "nominal"),
        "visual": (e.scaling.visual, "nominal"),
        "semantic": (scene, e.scaling.semantic),
    }


def check_sizes(run: RunDir) -> None:
    """Every size must be at most K' (D_RFT holds only the first K' successes of each (task, context)),
    and the settings must name the benchmark's condition and paraphrase."""
    from vlasteer.errors import check_name

    e = run.config.evaluate
    if e.scaling.sizes:
        bench = run.benchmark
        check_name("evaluate.scaling.visual condition", e.scaling.visual, bench.conditions)
        check_name("evaluate.scaling.semantic perturbation", e.scaling.semantic, bench.perturbations)
    sizes, k = e.scaling.sizes, run.config.rft.rollouts
    if sizes and max(sizes) > k:
        raise ConfigError(
            f"evaluate.scaling.sizes {sizes} asks for {max(sizes)} successful rollouts per (task, context), "
            f"but D_RFT keeps at most rft.rollouts = {k}; raise --rft.rollouts to {max(sizes)} (before "
            "`vlasteer rft`) or lower --evaluate.scaling.sizes"
        )


def _pairs(run: RunDir) -> list[dict[str, Any]]:
    info = json.loads(require(run.path("datasets", "D_rft.json"), "rft").read_text())
    return info["pairs"]


def subset_keys(run: RunDir, size: int) -> list[str]:
    """Store keys of the first ``size`` successful rollouts of each (task, context) in D_RFT."""
    return [k for pair in _pairs(run) for k in pair.get("keys", [])[:size]]


def rft_rows(run: RunDir, size: int) -> np.ndarray:
    """Indices of D_RFT rows from the first ``size`` successful episodes of each (task, context).

    ``vlasteer rft`` numbers the episodes of a pair ``pair * 10 000 + k`` with k the success's rank.
    """
    from vlasteer.language_dataset import load_run_dataset

    data = load_run_dataset(run.root, "rft")
    if data.episode is None:
        raise ConfigError(
            "D_RFT has no episode ids, so E3 cannot take its first s episodes; rerun `vlasteer rft` "
            "(delete RUN/datasets/D_rft.* first)"
        )
    return np.flatnonzero(np.asarray(data.episode) % 10_000 < size)


def rft_steps(run: RunDir, size: int) -> tuple[int, int]:
    """(optimiser steps, D_RFT rows) of π^RFT_s: the full-data steps times the subset's share of the rows."""
    from vlasteer.language_dataset import load_run_dataset
    from vlasteer.phases.rft import training_set

    d_rft = load_run_dataset(run.root, "rft")
    n = len(d_rft)
    rows = len(rft_rows(run, size))
    # the run's π^RFT trained on D_RFT and its replay rows (rft.replay): the same steps, the same share
    full = run.config.rft.train.total_steps(len(training_set(run, d_rft)[0]))
    return (full if size == run.config.rft.rollouts else max(1, math.ceil(full * rows / n))), rows


def train_rft(run: RunDir, size: int) -> Path:
    """π^RFT_s (the run's π^RFT when s = K'), trained for ``rft_steps``."""
    from vlasteer.language_dataset import load_run_dataset
    from vlasteer.lfps import train_lfp
    from vlasteer.phases.rft import training_set

    c = run.config
    if size == c.rft.rollouts:
        return require(run.checkpoint("rft"), "rft")
    out = run.path("checkpoints", "scaling", f"rft_{size}")
    index = rft_rows(run, size)
    if not len(index):
        raise ConfigError(
            f"D_RFT has no rows from the first {size} successful episodes; rerun `vlasteer rft`"
        )
    steps, _ = rft_steps(run, size)
    bs = c.rft.train.batch_size
    # with rft.replay, the subset gets its own replay rows in the same proportion as the run's π^RFT
    data, _ = training_set(run, load_run_dataset(run.root, "rft").subset(index), seed_offset=size)
    # max_steps decides; epochs only has to be large enough not to stop it earlier
    train = dataclasses.replace(
        c.rft.train, max_steps=steps, epochs=max(c.rft.train.epochs, math.ceil(steps * bs / len(data)))
    )
    summary = train_lfp(
        data,
        out,
        train,
        init=require(run.checkpoint("sft"), "sft"),
        device=c.device,
        progress=c.progress,
    )
    print(
        f"scaling: π^RFT_{size}: {summary.steps} steps on {len(index)} D_RFT rows "
        f"(+{len(data) - len(index)} replayed) -> {out}",
        file=sys.stderr,
    )
    return out


def vla_sft_steps(run: RunDir, size: int) -> tuple[int, int]:
    """(optimiser steps, samples) of π^VLA-SFT_s: ``vla_sft.steps`` times the subset's share of the samples."""
    from vlasteer.phases import vla_sft

    df = run.store.episodes()
    length = dict(zip(df["key"], df["length"], strict=True))
    samples = sum(int(length[k]) for k in subset_keys(run, size))
    every = sum(int(length[k]) for k in vla_sft.rft_keys(run))
    steps = run.config.vla_sft.steps
    return (
        steps if size == run.config.rft.rollouts else max(1, math.ceil(steps * samples / max(1, every)))
    ), samples


def train_vla_sft(run: RunDir, size: int) -> Path:
    """π^VLA-SFT_s (the run's π^VLA-SFT when s = K'), trained for ``vla_sft_steps``."""
    from vlasteer.phases import vla_sft

    if size == run.config.rft.rollouts:
        return vla_sft.train_vla_sft(run)
    out = run.path("checkpoints", "scaling", f"vla_sft_{size}.pt")
    if out.is_file():
        return out
    steps, _ = vla_sft_steps(run, size)
    return vla_sft.train_vla_sft(run, keys=subset_keys(run, size), out=out, steps=steps)


def rollouts(run: RunDir) -> dict[tuple[str, int, str, str], list[Any]]:
    """(method, size, setting, task) -> results; identical specs for every method and size."""
    from vlasteer.phases.factories import builtin_vla
    from vlasteer.phases.factories import closed_loop
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import TaskInstruction
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c, e = run.config, run.config.evaluate
    check_sizes(run)
    first = stage_seed("evaluate", c.seed, c.seed_block) + SEED_OFFSET
    rollout = RolloutConfig(progress=False, rng_seed=c.seed)
    models = {}
    for s in e.scaling.sizes:
        models[("rft", s)] = (run.vla_factory(), partial(closed_loop, str(train_rft(run, s)), c.device))
        if "vla_sft" in methods(run):
            models[("vla_sft", s)] = (partial(builtin_vla, str(train_vla_sft(run, s))), TaskInstruction)
    plan, jobs = [], []
    for (method, s), (vla, source) in models.items():
        for name, (cond, pert) in settings(run).items():
            for task in c.exp.tasks:
                plan.append((method, s, name, task))
                jobs.append(
                    Job(
                        name=f"eval/scaling/{method}/{s}/{name}/{task}",
                        env=run.env_factory(),
                        vla=vla,
                        source=source,
                        specs=tuple(
                            EpisodeSpec(task, cond, first + i, pert) for i in range(e.scaling.rollouts)
                        ),
                        rollout=rollout,
                        meta={"stage": "evaluate", "method": method, "scaling": s},
                    )
                )
    return dict(zip(plan, run.run_jobs(jobs), strict=True))


def _dict(cell: Cell) -> dict[str, Any]:
    return {"mean": cell.mean, "se": cell.se, "n": cell.n}


def experiment_e3(run: RunDir) -> Experiment:
    c, e = run.config, run.config.evaluate
    res = rollouts(run)
    sizes, names, ms = e.scaling.sizes, list(settings(run)), methods(run)

    def pooled(method: str, s: int, setting: str | None) -> Cell:
        return cell(
            [
                r
                for (m, k, n, _), rs in res.items()
                if m == method and k == s and setting in (None, n)
                for r in rs
            ]
        )

    series = {
        label(m): {n: [{"rollouts": s, **_dict(pooled(m, s, n))} for s in sizes] for n in names} for m in ms
    }
    rows = tuple((label(m), n, *[pooled(m, s, n) for s in sizes]) for n in names for m in ms)
    rows += tuple((label(m), "all", *[pooled(m, s, None) for s in sizes]) for m in ms)
    per_task = tuple(
        (f"{label(m)} / {t}", *[cell([r for n in names for r in res[(m, s, n, t)]]) for s in sizes])
        for m in ms
        for t in c.exp.tasks
    )
    got = {s: len(subset_keys(run, s)) for s in sizes}
    train = {}
    for s in sizes:
        (rs, rows_s), (vs, samples) = (
            rft_steps(run, s),
            (vla_sft_steps(run, s) if "vla_sft" in ms else (None, None)),
        )
        train[s] = {
            "episodes": got[s],
            "rft_steps": rs,
            "rft_rows": rows_s,
            "vla_sft_steps": vs,
            "vla_sft_samples": samples,
        }
    pairs = len(_pairs(run))
    short = [s for s in sizes if got[s] < s * pairs]
    where = ", ".join(f"{n} = {cond}/{pert}" for n, (cond, pert) in settings(run).items())
    notes = [
        f"{e.scaling.rollouts} closed-loop rollouts per (method, size, setting, task) on identical seeds; "
        f"settings: {where}; success ± binomial s.e.",
        "Both methods learn from the same episodes: the first s successful ℓ* rollouts of each (task, context) "
        "in D_RFT. RFT: the LFP fine-tuned from π^SFT on their D_RFT rows, run ungated (always steers; the "
        "head was fitted to the full-data π^RFT). VLA-SFT: the built-in VLA behaviour-cloned on their steps, "
        "told the task instruction.",
        "Training length is a fixed number of epochs: a size's optimiser steps are the full-data model's "
        f"(K' = {c.rft.rollouts}) times its share of the data (RFT: D_RFT rows, VLA-SFT: control steps); "
        "at s = K' the run's own π^RFT and π^VLA-SFT are used. Steps: "
        + "; ".join(
            f"s={s}: RFT {train[s]['rft_steps']}, VLA-SFT {train[s]['vla_sft_steps']}" for s in sizes
        ),
    ]
    if short:
        notes.append(
            "D_RFT had fewer successes than asked for some (task, context): sizes "
            + ", ".join(f"{s} (got {got[s]} of {s * pairs} episodes)" for s in short)
        )
    return Experiment(
        "E3",
        "Data scaling: RFT against VLA-SFT by successful fine-tuning rollouts",
        tables=(
            Table(
                "Success by successful rollouts per (task, context) used for fine-tuning",
                ("method", "setting", *[str(s) for s in sizes]),
                rows,
            ),
            Table(
                "Per task (pooled over settings)",
                ("method / task", *[str(s) for s in sizes]),
                per_task,
            ),
        ),
        series={
            "scaling": series,
            "episodes": [Episodes.of(m, rs, size=k) for (m, k, _, _), rs in res.items() if rs],
            "settings": {n: list(v) for n, v in settings(run).items()},
            "training": {str(s): train[s] for s in sizes},
        },
        notes=tuple(notes),
    )
