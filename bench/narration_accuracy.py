"""How well does a trained LFP narrate along its *own* closed-loop rollouts?

    OMP_NUM_THREADS=1 .venv/bin/python bench/narration_accuracy.py --lfp runs/demo/checkpoints/sft \
        --episodes 16 --json docs/results/narration_accuracy.json
    ... --seed-block development|sealed    # sealed: a final run, appended to docs/results/sealed_runs.jsonl

Offline exact match on held-out narration (bench/lfp_builtin.py) scores the LFP on states the base VLA
visited. Closed loop, the LFP's language moves the VLA into states of its own, and a wrong label there is
what stalls an episode. This rolls ``ClosedLoopLFP`` in the LFP's scene on every training task and
compares the prompt at every replan step with the simulator's current subtask (``env.current_subtask``,
recorded by the rollout engine): per task, success and the fraction of replan steps whose label agrees.

To say where the wrong labels are, each row also splits them: ``errors_at_boundary`` is the share of wrong
labels within one replan step of a change of the simulator's subtask (a label that lags or leads the change:
the frame there can show either subtask), and ``confusions`` the most frequent (subtask, said) pairs.
``seeds`` and ``successes`` list every episode, so two LFPs benched on the same seeds can be paired.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.envs.tabletop import TRAIN_TASKS
from vlasteer.envs.tabletop import TabletopConfig
from vlasteer.envs.tabletop import TabletopEnv
from vlasteer.language_policy import load
from vlasteer.ledger import add_seed_block_flags
from vlasteer.ledger import bench_ledger
from vlasteer.ledger import record_bench
from vlasteer.phases.rundir import block_seed
from vlasteer.rollouts.language_sources import ClosedLoopLFP
from vlasteer.rollouts.rollout import run_episodes
from vlasteer.vlas.builtin import load_builtin_vla


def near_boundary(subtasks: list[str]) -> np.ndarray:
    """(T,) bool: replan step t is within one step of a change of the subtask (t-1 → t or t → t+1)."""
    s = np.asarray(subtasks, dtype=object)
    change = np.zeros(len(s), dtype=bool)
    if len(s) > 1:
        diff = s[1:] != s[:-1]
        change[1:] |= diff
        change[:-1] |= diff
    return change


def error_breakdown(results, top: int = 3) -> dict:
    """Of the wrong labels in ``results``: the share near a subtask change, and the top (subtask, said) pairs."""
    wrong = boundary = 0
    pairs: dict[tuple[str, str], int] = {}
    for r in results:
        said, truth = list(r.prompts), list(r.subtasks)[: len(r.prompts)]
        near = near_boundary(truth)
        for p, s, b in zip(said, truth, near, strict=False):
            if p != s:
                wrong += 1
                boundary += int(b)
                pairs[(s, p)] = pairs.get((s, p), 0) + 1
    common = sorted(pairs.items(), key=lambda kv: -kv[1])[:top]
    return {
        "wrong_labels": wrong,
        "errors_at_boundary": boundary / wrong if wrong else float("nan"),
        "confusions": [{"subtask": s, "said": p, "count": n} for (s, p), n in common],
    }


SEED0 = 600_000
"""Far from the VLA's demonstrations and every pipeline stage's seeds (in the evaluation block; the other
blocks move it by their offset, ``phases/rundir.block_seed``)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lfp", required=True, help="a saved LFP directory (e.g. RUN/checkpoints/sft)")
    ap.add_argument("--episodes", type=int, default=16, help="closed-loop episodes per task")
    ap.add_argument("--condition", default="viewpoint", help="the scene (default: the LFP's training scene)")
    ap.add_argument("--json", default="", help="write the table here")
    add_seed_block_flags(ap)
    args = ap.parse_args()
    ledger = bench_ledger(ap, args)
    first = block_seed(SEED0, args.seed_block)
    rows = bench_rows(args.lfp, args.episodes, args.condition, first)
    out = {
        "lfp": args.lfp,
        "condition": args.condition,
        "seed_block": args.seed_block,
        "first_seed": first,
        "rows": rows,
    }
    if args.json:
        write_json(args.json, out)
    record_bench(ledger, "bench/narration_accuracy", out, seed=0)


def bench_rows(lfp: str, episodes: int, condition: str, first: int, progress: bool = True) -> list[dict]:
    """One row per training task: ``episodes`` closed-loop episodes of the LFP at ``lfp`` from seed ``first``."""
    torch.set_num_threads(1)
    vla = load_builtin_vla(None)
    specs = [EpisodeSpec(t, condition, first + i, "nominal") for t in TRAIN_TASKS for i in range(episodes)]
    env = TabletopEnv(num_envs=min(128, len(specs)), config=TabletopConfig(image_size=vla.cfg.image_size))
    results = run_episodes(env, vla, ClosedLoopLFP(load(lfp)), specs, rng_seed=0, progress=progress)
    rows = []
    for task in TRAIN_TASKS:
        mine = [r for r in results if r.spec.task == task and r.ok]
        agree = [np.mean([p == s for p, s in zip(r.prompts, r.subtasks, strict=False)]) for r in mine]
        rows.append(
            {
                "task": task,
                "episodes": len(mine),
                "success": float(np.mean([r.success for r in mine])),
                "seeds": [int(r.spec.seed) for r in mine],
                "successes": [bool(r.success) for r in mine],
                "label_accuracy": float(np.mean(agree)),
                **error_breakdown(mine),
            }
        )
        r = rows[-1]
        print(
            f"{task:14s} success {r['success']:.2f}  label accuracy {r['label_accuracy']:.2f}  "
            f"wrong labels at a subtask change {r['errors_at_boundary']:.2f} of {r['wrong_labels']}"
        )
        for c in r["confusions"]:
            print(f"    {c['count']:4d} x  subtask {c['subtask']!r}  said {c['said']!r}")
    return rows


if __name__ == "__main__":
    main()
