"""``vlasteer rft --run DIR``: rejection fine-tuning, π^RFT from π^SFT on successful rollouts of ℓ*.

    vlasteer rft --run runs/x
    vlasteer rft --run runs/x --rft.rollouts 10       # E3's data-size knob (10, 30 or 50)

For each searched (task, context), ℓ* (from ``RUN/search/results.json``) is replayed open-loop by replan
step in rounds of ``rft.round_size`` on-policy rollouts until K' = ``rft.rollouts`` have succeeded (or
``rft.max_rounds`` rounds). Every replan step of the first K' successful ones gives a row
(o_t, task instruction, ℓ*_t) of D_RFT (``RUN/datasets/D_rft.npz``), and the LFP is fine-tuned from the SFT
checkpoint with the ``rft`` hyperparameters into ``RUN/checkpoints/rft``. Rollouts come from the store and
training resumes from its last checkpoint, so a rerun after a kill redoes nothing.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
import time
from collections.abc import Callable
from collections.abc import Sequence
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_config
from vlasteer.phases.rundir import stage_seed
from vlasteer.phases.schema import parse_context
from vlasteer.phases.search import context_id
from vlasteer.phases.search import sft_closed_loop

if TYPE_CHECKING:
    import pandas as pd

    from vlasteer.language_dataset import LanguageDataset


def sequence_digest(sequence: list[str]) -> str:
    """A short stable name for a language sequence (store job names)."""
    return hashlib.sha1("\n".join(sequence).encode()).hexdigest()[:10]


def distilled(entry: dict, rule: str) -> bool:
    """Whether RFT distils this search result's ℓ* under ``rft.distil`` (all, positive, lcb)."""
    if rule == "all":
        return True
    d, se = entry["delta_hat"], entry.get("delta_se") or 0.0
    return d > 0 if rule == "positive" else d - 1.96 * se > 0


def collect(run: RunDir, prefix: str = "rft") -> dict:
    """Successful ℓ* rollouts per (task, context) → D_RFT rows; returns the collection summary.

    ``prefix`` starts the store job names (E5's distilled variants use their own, so no variant reuses
    another's rollouts).
    """
    from vlasteer.language_dataset import LanguageDataset
    from vlasteer.rollouts.executor import Job
    from vlasteer.rollouts.language_sources import OpenLoopSequence
    from vlasteer.rollouts.rollout_config import RolloutConfig

    c = run.config
    results = json.loads(require(run.path("search", "results.json"), "search").read_text())
    want, size = c.rft.rollouts, c.rft.round_size
    first = stage_seed("rft", c.seed, c.seed_block)
    rollout = RolloutConfig(progress=False, record_steps=True, rng_seed=c.seed)
    kept = [e for e in results["searches"] if distilled(e, c.rft.distil)]
    for e in results["searches"]:
        if e not in kept:
            print(
                f"rft: {e['task']} @ {e['context']}: ℓ* not distilled (Δ̂ = {e['delta_hat']:+.2f} ± "
                f"{e.get('delta_se') or 0.0:.2f}, rft.distil = {c.rft.distil})",
                file=sys.stderr,
            )
    state = {}
    for e in kept:
        if e.get("best_source") == "sft_closed_loop":
            # π^SFT's own closed loop won: distil its successful rollouts (expert iteration on π^SFT)
            source, digest = sft_closed_loop(run)
            kind = "sft_closed_loop"
        else:
            # ℓ*'s digest is in the name: a redone search that picks another ℓ* never reuses these
            source = partial(OpenLoopSequence, tuple(e["best_sequence"]))
            digest = sequence_digest(e["best_sequence"])
            kind = "l_star_open_loop"
        state[(e["task"], e["context"])] = {"source": source, "digest": digest, "kind": kind, "jobs": []}
    for r in range(c.rft.max_rounds):
        jobs = []
        for (task, context), st in state.items():
            successes = int(run.episodes_of(st["jobs"])["success"].sum())
            if successes >= want:
                continue
            condition, perturbation = parse_context(context)
            jobs.append(
                Job(
                    name=f"{prefix}/{task}/{context_id(context)}/{st['digest']}/round{r}",
                    env=run.env_factory(),
                    vla=run.vla_factory(),
                    source=st["source"],
                    specs=tuple(
                        EpisodeSpec(task, condition, first + r * size + i, perturbation) for i in range(size)
                    ),
                    rollout=rollout,
                    meta={"stage": "rft", "source": st["kind"]},
                )
            )
            st["jobs"].append(jobs[-1].name)
        if not jobs:
            break
        run.run_jobs(jobs)
    pairs = [(task, context, run.episodes_of(st["jobs"])) for (task, context), st in state.items()]
    rows, per_pair = d_rft_rows(pairs, want, run.store.load_steps)
    for entry in per_pair:
        if entry["successful"] < want:
            print(
                f"rft: only {entry['successful']} of {want} successful rollouts of ℓ* for {entry['task']} @ "
                f"{entry['context']} after {c.rft.max_rounds} rounds; training on what there is",
                file=sys.stderr,
            )
    if not rows and kept:
        raise VlasteerError(
            "no rollout of any ℓ* succeeded, so D_RFT is empty; raise rft.max_rounds or rft.round_size"
        )
    if rows:
        LanguageDataset.from_rows(rows).save(run.dataset("rft"))
    skipped = [
        {"task": e["task"], "context": e["context"], "delta_hat": e["delta_hat"]}
        for e in results["searches"]
        if e not in kept
    ]
    info = {"rows": len(rows), "pairs": per_pair, "distil": c.rft.distil, "not_distilled": skipped}
    write_json(run.path("datasets", "D_rft.json"), info)
    return info


def d_rft_rows(
    pairs: Sequence[tuple[str, str, pd.DataFrame]],
    want: int,
    load_steps: Callable[[str], dict[str, np.ndarray]],
) -> tuple[list[dict], list[dict]]:
    """D_RFT rows and the per-pair summary from each (task, context)'s stored ℓ* episodes.

    The first ``want`` successful episodes with recorded steps (by job, then index) give one row per replan
    step t: (o_t, the episode's instruction, ℓ*_t), o_t being step t·h of the stored steps (h = replan_steps).
    """
    rows, per_pair = [], []
    for task, context, df in pairs:
        episodes = df.sort_values(["job", "index"]).to_dict("records") if len(df) else []
        # a string path: the store reads a missing path back as None or, beside stored ones, as NaN
        good = [row for row in episodes if row["success"] and isinstance(row.get("steps_path"), str)][:want]
        for k, row in enumerate(good):
            steps = load_steps(row["key"])
            h = max(1, int(row["replan_steps"]))
            agent, wrist = steps["agent_image"][::h], steps["wrist_image"][::h]
            state = steps["state"][::h] if "state" in steps else None
            prompts = list(row["prompts"])
            for t in range(min(len(agent), len(prompts))):
                rows.append(
                    {
                        "agent_image": agent[t],
                        "wrist_image": wrist[t],
                        "initial_image": agent[0],
                        "task": row["instruction"],
                        "target": prompts[t],
                        "episode": len(per_pair) * 10_000 + k,
                        "step": t,
                        **({} if state is None else {"state": state[t]}),
                        "previous": prompts[t - 1] if t else "",
                    }
                )
        per_pair.append(
            {
                "task": task,
                "context": context,
                "rollouts": len(episodes),
                "successful": len(good),
                "wanted": want,
                "keys": [row["key"] for row in good],
                "success_rate": float(np.mean([r["success"] for r in episodes])) if episodes else None,
            }
        )
    return rows, per_pair


def sft_dataset_name(run: RunDir) -> str:
    """The dataset π^SFT last trained on: D_nar, or the last on-policy round's D_nar_round{r}."""
    rounds = run.config.sft.onpolicy_rounds
    return f"nar_round{rounds}" if rounds else "nar"


def replay_rows(run: RunDir, d_rft: LanguageDataset, seed_offset: int = 0) -> LanguageDataset | None:
    """``rft.replay`` rows of π^SFT's training data per D_RFT row, from instructions D_RFT has none of.

    Drawn without replacement with the run's seed (all of them when there are fewer); None when
    ``rft.replay`` is 0 or no such row exists.
    """
    from vlasteer.language_dataset import load_run_dataset

    want = round(run.config.rft.replay * len(d_rft))
    if want <= 0:
        return None
    sft = load_run_dataset(run.root, sft_dataset_name(run))
    told = set(d_rft.task)
    pool = np.array([i for i, t in enumerate(sft.task) if t not in told], dtype=np.int64)
    if not len(pool):
        return None
    rng = np.random.default_rng(run.config.seed + seed_offset)
    pick = np.sort(rng.choice(pool, size=min(want, len(pool)), replace=False))
    return sft.subset(pick)


def training_set(run: RunDir, d_rft: LanguageDataset, seed_offset: int = 0) -> tuple[LanguageDataset, dict]:
    """What RFT fine-tunes on: D_RFT plus its replay rows (``replay_rows``), and a summary of the replay."""
    from vlasteer.language_dataset import LanguageDataset

    extra = replay_rows(run, d_rft, seed_offset)
    if extra is None:
        return d_rft, {"rows": 0}
    summary = {"rows": len(extra), "per_d_rft_row": run.config.rft.replay, "from": sft_dataset_name(run)}
    summary["instructions"] = sorted(set(extra.task))
    return LanguageDataset.concat([d_rft, extra]), summary


def run_rft(run: RunDir, prefix: str = "rft") -> dict:
    """Collect D_RFT (store jobs named ``prefix/...``) and fine-tune π^RFT from the run's π^SFT."""
    from vlasteer.language_dataset import load_run_dataset
    from vlasteer.lfps import train_lfp

    t0 = time.perf_counter()
    c = run.config
    pairs = len(c.exp.tasks) * len(c.search.contexts)
    header(
        5,
        "rft",
        f"collect K'={c.rft.rollouts} successful ℓ* rollouts x {pairs} (task, context), then fine-tune",
        rollouts=pairs * c.rft.round_size * 2,
        train_steps=c.rft.train.max_steps or 0,
    )
    info = collect(run, prefix)
    if not info["rows"]:
        # no ℓ* passed rft.distil: nothing to distil, so π^RFT is π^SFT (the gate decides where it steers)
        out = run.checkpoint("rft")
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(require(run.checkpoint("sft"), "sft"), out)
        info["train"] = {"steps": 0, "copied_from": "sft"}
        write_json(run.path("datasets", "D_rft.json"), info)
        run.mark_finished("rft", time.perf_counter() - t0, rows=0, checkpoint=str(out))
        return info
    data, info["replay"] = training_set(run, load_run_dataset(run.root, "rft"))
    summary = train_lfp(
        data,
        run.checkpoint("rft"),
        c.rft.train,
        init=require(run.checkpoint("sft"), "sft"),
        device=c.device,
        progress=c.progress,
    )
    info["train"] = {
        "steps": summary.steps,
        "first_loss": summary.first_loss,
        "final_loss": summary.final_loss,
    }
    write_json(run.path("datasets", "D_rft.json"), info)
    run.mark_finished(
        "rft", time.perf_counter() - t0, rows=info["rows"], checkpoint=str(run.checkpoint("rft"))
    )
    return info


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(
        argv, "vlasteer rft", "Rejection fine-tuning on successful rollouts of ℓ* (resumable)."
    )
    run_rft(open_run(cfg))
    return 0
