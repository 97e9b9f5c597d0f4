"""Does a trained LFP fit the rows it was trained on? Open-loop label accuracy per task and per round.

    OMP_NUM_THREADS=1 .venv/bin/python bench/narration_fit.py --run runs/dev [--lfp PATH] \
        [--dataset nar_round3] [--held-out OTHER.npz] [--json OUT.json]

``bench/narration_accuracy.py`` scores π^SFT closed loop, where a wrong label can hold an episode in place.
When a task's closed-loop accuracy is low, two causes look the same there: the LFP never fitted that task's
rows (an optimisation failure), or it fitted them and the closed-loop states differ (a coverage failure).
This bench tells them apart without a rollout: it decodes the LFP (greedy, as in closed loop) on every row
of the run's last training set (``RUN/datasets/D_nar_round{R}.npz`` for R on-policy rounds; ``D_nar`` with
none) and reports, per task description, the share of rows whose line equals the narrator's label, split
by where the rows came from (round 0 = D_nar's base-VLA videos, round r = π^SFT_{r-1}'s own rollouts;
``episode // 1_000_000``, as ``phases/onpolicy.py`` numbers them), with the commonest (label, said) pairs.
``--held-out`` scores rows the LFP never trained on the same way, e.g. a later round's dataset of a copy
with one more round. Nothing is rolled out and no seed block is read: the rows are the run's own.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from vlasteer.config import write_json
from vlasteer.language_dataset import LanguageDataset
from vlasteer.language_policy import load
from vlasteer.phases.onpolicy import ROUND_EPISODES
from vlasteer.phases.row_fit import said


def fit_table(lines: np.ndarray, data: LanguageDataset, top: int = 2) -> list[dict]:
    """Per task description: rows, accuracy, accuracy per round of origin, and the commonest misreads."""
    tasks, targets = np.asarray(data.task, dtype=object), np.asarray(data.target, dtype=object)
    episodes = np.asarray(data.episode) if data.episode is not None else np.zeros(len(data), np.int64)
    rounds = episodes // ROUND_EPISODES
    out = []
    for task in sorted(set(tasks)):
        m = tasks == task
        right = lines[m] == targets[m]
        wrong = Counter((t, s) for t, s in zip(targets[m], lines[m], strict=True) if t != s)
        out.append(
            {
                "task": str(task),
                "rows": int(m.sum()),
                "accuracy": float(right.mean()),
                "by_round": {
                    str(int(r)): float(right[rounds[m] == r].mean()) for r in sorted(set(rounds[m].tolist()))
                },
                "confusions": [{"label": t, "said": s, "count": n} for (t, s), n in wrong.most_common(top)],
            }
        )
    return out


def last_dataset(run: Path) -> str:
    """``nar_round{R}`` for the highest R the run wrote, else ``nar``."""
    rounds = sorted(
        int(p.stem.removeprefix("D_nar_round")) for p in (run / "datasets").glob("D_nar_round*.npz")
    )
    return f"nar_round{rounds[-1]}" if rounds else "nar"


def _print(title: str, rows: list[dict]) -> None:
    print(title)
    for r in rows:
        by = " ".join(f"r{k} {v:.2f}" for k, v in r["by_round"].items())
        print(f"  {r['task'][:60]:60s} {r['accuracy']:.2f} of {r['rows']:5d}  ({by})")
        for c in r["confusions"]:
            print(f"      {c['count']:5d} x  label {c['label']!r}  said {c['said']!r}")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="a run whose sft stage finished")
    ap.add_argument("--lfp", type=Path, help="the LFP to score (default RUN/checkpoints/sft)")
    ap.add_argument("--dataset", default="", help="RUN/datasets/D_{NAME}.npz (default: the last round's)")
    ap.add_argument("--held-out", type=Path, help="also score this .npz's rows the LFP never trained on")
    ap.add_argument("--json", default="", help="write the tables here")
    args = ap.parse_args(argv)
    name = args.dataset or last_dataset(args.run)
    path = args.run / "datasets" / f"D_{name}.npz"
    lfp_path = args.lfp or args.run / "checkpoints" / "sft"
    for p, what in ((path, "--dataset"), (lfp_path / "lfp.json", "--lfp")):
        if not p.is_file():
            ap.error(f"{p} does not exist; check --run and {what}")
    lfp = load(lfp_path)
    train = LanguageDataset.load(path)
    out = {"run": str(args.run), "lfp": str(lfp_path), "dataset": name}
    out["train"] = fit_table(said(lfp, train), train)
    _print(f"{lfp_path} on its training rows ({path})", out["train"])
    if args.held_out:
        held = LanguageDataset.load(args.held_out)
        seen = set(np.asarray(train.episode).tolist()) if train.episode is not None else set()
        if held.episode is not None and seen:
            held = held.subset(np.flatnonzero(~np.isin(np.asarray(held.episode), list(seen))))
        out["held_out"] = {"dataset": str(args.held_out), "rows": fit_table(said(lfp, held), held)}
        _print(f"... on rows it never trained on ({args.held_out})", out["held_out"]["rows"])
    if args.json:
        write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
