"""Paired differences between several runs' π^RFT, the VLA and π^SFT, from their training-condition benches.

    OMP_NUM_THREADS=1 .venv/bin/python bench/rft_levers_ablation.py --base A \
        --arm all=A --arm sft_arm=B --arm sft_arm+lcb=C --json docs/results/rft_levers_development.json

Each RUN is a run directory on which ``bench/training_condition.py --seed-block development`` has run
(``--methods vla,sft,nr`` on the ``--base`` run, ``--methods nr`` on the others; ``--method rft`` or ``cp``
compares those methods instead, each arm's own gate included; ``--method sft`` compares the runs' π^SFT, for
changes to Phase 1). Where the base run's bench also ran the reference arm ``oracle`` (the simulator's subtask
at every replan step), every arm and π^SFT are paired with it too. The runs must share their
seed block and run seed, so the bench's episodes have the same seeds in every run: differences are paired
per (task, seed), pooled over tasks (``vlasteer.stats.paired.pooled_difference``), each with its 95 %
interval and three-valued verdict. NR is each run's π^RFT never refusing, so the gate plays no part.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vlasteer.rollouts.store import EpisodeStore
from vlasteer.stats.paired import pooled_difference
from vlasteer.stats.paired import verdict


def outcomes(run: Path, method: str) -> dict[tuple[str, int], bool]:
    """(task, seed) -> success of the training-condition bench's ``method`` episodes in ``run``'s store."""
    df = EpisodeStore(run / "store").episodes()
    df = df[df["job"].str.startswith("bench/training_condition/") & df["job"].str.contains(f"/{method}/")]
    df = df[df["error"].isna()]
    return {(r.task, int(r.seed)): bool(r.success) for r in df.itertuples()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="run whose store holds the vla and sft episodes")
    ap.add_argument(
        "--arm", action="append", required=True, help="LABEL=RUN: a run whose --method episodes are compared"
    )
    ap.add_argument(
        "--method",
        default="nr",
        choices=("nr", "rft", "cp", "sft"),
        help="each arm's method: nr (π^RFT never refusing, the default), rft (its threshold-0 gate), cp or sft",
    )
    ap.add_argument("--json", default="", help="write the table here")
    args = ap.parse_args()
    arms = {"VLA": outcomes(args.base, "vla"), "SFT": outcomes(args.base, "sft")}
    oracle = outcomes(args.base, "oracle")
    if oracle:
        arms["Oracle"] = oracle
    for spec in args.arm:
        label, _, run = spec.partition("=")
        arms[f"{args.method.upper()}[{label}]"] = outcomes(Path(run), args.method)
    tasks = sorted({t for t, _ in arms["VLA"]})
    rft = [k for k in arms if k.endswith("]")]
    pairs = [(r, "VLA") for r in rft] + [("SFT", "VLA")] + [(r, "SFT") for r in rft]
    pairs += [(b, a) for i, a in enumerate(rft) for b in rft[i + 1 :]]
    if oracle:
        pairs += [("Oracle", "VLA"), ("SFT", "Oracle")] + [(r, "Oracle") for r in rft]
    out = {"arms": {k: {"n": len(v), "rate": float(np.mean(list(v.values())))} for k, v in arms.items()}}
    out["diffs"], out["per_task"] = {}, {}
    for a, b in pairs:
        cells = []
        for t in tasks:
            seeds = sorted(s for (tt, s) in arms[a] if tt == t and (t, s) in arms[b])
            cells.append(([arms[a][(t, s)] for s in seeds], [arms[b][(t, s)] for s in seeds]))
        d = pooled_difference([(np.array(x, float), np.array(y, float)) for x, y in cells])
        out["diffs"][f"{a} - {b}"] = {"mean": d.mean, "lo": d.lo, "hi": d.hi, "n": d.n, "verdict": verdict(d)}
        print(
            f"{a} - {b}: {100 * d.mean:+.1f} pp [{100 * d.lo:+.1f}, {100 * d.hi:+.1f}] (n={d.n}, {d.method}) {verdict(d)}"
        )
    for t in tasks:
        out["per_task"][t] = {
            k: float(np.mean([v[(tt, s)] for (tt, s) in v if tt == t])) for k, v in arms.items()
        }
        print(f"  {t}: " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in out["per_task"][t].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
