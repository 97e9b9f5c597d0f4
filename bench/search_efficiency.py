"""Experiment E8 on synthetic bandits: rollouts spent against how often the true best is chosen.

Usage:
    OMP_NUM_THREADS=1 .venv/bin/python bench/search_efficiency.py --reps 300 --json docs/results/search_efficiency.json

Each repetition draws one search problem: a base success rate and 16 candidate success rates
around it (the paper's N = 16 perturbations), in one of three scenarios. Every method then
searches the *same* problem with the *same* pre-drawn rollout outcomes (rollout i of arm a is
outcome[a, i], so the methods are compared on common random numbers, as seeded episodes would
be). Because the bandit is synthetic the true best is known exactly; on the tabletop the same
comparison uses a many-rollout estimate of the truth instead.

Reported per method and scenario: candidate rollouts spent, sequential rounds (batches that must
finish before the next is planned: wall-clock on a parallel executor), P(true best chosen), P(chosen is
within 0.05 of the best), mean simple regret (best mean − chosen mean), and the winner's-curse
bias of the chosen candidate's Δ̂ (Δ̂ − Δ), each with its standard error over repetitions. The
target from issue 6 is the adaptive method matching successive halving's selection quality with
at most half of its rollouts; the summary states whether it did, from paired differences.

The experiment lives in ``vlasteer.phases.search_efficiency``; this script is its CLI.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.phases.search_efficiency import BanditArgs
from vlasteer.phases.search_efficiency import e8_bandits
from vlasteer.phases.search_efficiency import format_e8


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(BanditArgs, argv, prog="bench/search_efficiency.py", description=__doc__.split("\n\n")[0])
    t0 = time.perf_counter()
    rows, verdicts = e8_bandits(args)
    elapsed = time.perf_counter() - t0

    print(format_e8(rows, verdicts))
    print(f"\n{args.reps} repetitions per scenario, {elapsed:.0f} s (shared 2-core machine).")
    if args.json:
        write_json(
            args.json,
            {
                "experiment": "E8",
                "args": args,
                "rows": rows,
                "verdicts": verdicts,
                "elapsed_s": elapsed,
                "note": "synthetic Bernoulli bandits; common random numbers across methods; true means known",
            },
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
