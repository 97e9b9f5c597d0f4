"""Built-in LFP training speed on 1 and 2 torch threads (``sft.train.threads``), on a run's narrated rows.

    OMP_NUM_THREADS=1 .venv/bin/python bench/lfp_train_threads.py --run runs/demo \
        --json docs/results/lfp_train_threads.json

Trains a fresh built-in LFP from the ``builtin-sft`` preset on the run's ``D_nar`` for ``--steps`` steps,
once per thread count, interleaved (1, 2, 1, 2, ...) ``--repeats`` times so load from other processes falls
on both; reports steps/s per run and the median ratio against one thread. No checkpoints are written.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from vlasteer.config import write_json
from vlasteer.language_dataset import load_run_dataset
from vlasteer.lfp_train_config import train_preset
from vlasteer.lfps import train_lfp


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a run directory with datasets/D_nar.npz")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.steps < 1 or args.repeats < 1 or min(args.threads) < 1:
        ap.error("--steps, --repeats and every --threads value must be at least 1")
    dataset = load_run_dataset(args.run, "nar")
    base = replace(train_preset("builtin", "sft"), max_steps=args.steps, checkpoint_every=10**9)
    rates: dict[int, list[float]] = {t: [] for t in args.threads}
    for _ in range(args.repeats):
        for t in args.threads:
            with tempfile.TemporaryDirectory() as out:
                t0 = time.perf_counter()
                train_lfp(dataset, out, replace(base, threads=t), backend="builtin", progress=False)
                rates[t].append(args.steps / (time.perf_counter() - t0))
            print(f"threads {t}: {rates[t][-1]:.2f} steps/s", file=sys.stderr)
    first = args.threads[0]
    result = {
        "run": str(args.run),
        "rows": len(dataset),
        "steps": args.steps,
        "steps_per_s": {str(t): r for t, r in rates.items()},
        "ratio_vs_first_median": {
            str(t): statistics.median(a / b for a, b in zip(rates[t], rates[first], strict=True))
            for t in args.threads
        },
    }
    print(result["ratio_vs_first_median"])
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
