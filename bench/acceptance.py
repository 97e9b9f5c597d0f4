"""Issue 14's acceptance comparisons, read from a finished run's E1 and E2 records.

    .venv/bin/python bench/acceptance.py --run runs/demo-final [--json out.json]

Every line is a paired difference on the seeds both methods ran (``vlasteer.stats.paired``: the 95 %
normal interval, or the bootstrap over seeds at small n), with the three-valued verdict of "the first
beats the second". Nothing is rolled out: the numbers are the run's own episodes.
- pooled over every E1 condition and perturbation: CP − VLA, RFT − NR, CP − RFT, NR − VLA, SFT − VLA;
- CP − VLA per condition (the claim: in no condition is it contradicted);
- RFT − VLA-SFT pooled over the conditions other than the LFP's training scene (the OOD claim);
- RFT − VLA per Compose task (E2).

``--baseline OTHER_RUN`` adds, per method, this run − OTHER_RUN on the E1 seeds both ran (two runs of one
preset and seed block share their E1 seeds, so a method is paired with itself across the runs):

    .venv/bin/python bench/acceptance.py --run dev-vocab --baseline dev-h1
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

from vlasteer.config import write_json
from vlasteer.phases.snapshot import load_snapshot
from vlasteer.results import episodes
from vlasteer.results import load_experiments
from vlasteer.stats.paired import paired_difference
from vlasteer.stats.paired import verdict


def outcomes(run: Path, exp: str) -> dict[str, dict[tuple, float]]:
    """arm -> (condition, perturbation, task, seed) -> success, from the run's ``exp`` records."""
    by: dict[str, dict[tuple, float]] = defaultdict(dict)
    for e in episodes(load_experiments(run, [exp])[exp]):
        for seed, ok in zip(e.seeds, e.success, strict=True):
            by[e.arm][(e.condition, e.perturbation, e.task, seed)] = float(ok)
    return by


def compare(by, a: str, b: str, label: str, keep=lambda key: True) -> dict:
    common = sorted(k for k in by[a] if k in by[b] and keep(k))
    d = paired_difference([by[a][k] for k in common], [by[b][k] for k in common])
    row = {
        "comparison": f"{a} - {b}",
        "where": label,
        "diff": d.mean,
        "ci95": [d.lo, d.hi],
        "interval": d.method,
        "n": d.n,
        "verdict": verdict(d),
    }
    print(
        f"{label:28s} {a} − {b}: {100 * d.mean:+.1f} pp [{100 * d.lo:+.1f}, {100 * d.hi:+.1f}] "
        f"n = {d.n} ({d.method}) {row['verdict']}"
    )
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, type=Path, help="a run whose evaluate stage finished")
    ap.add_argument("--json", default="", help="write the rows here")
    ap.add_argument("--baseline", type=Path, help="also each method: this run - BASELINE on shared E1 seeds")
    args = ap.parse_args()
    scene = load_snapshot(args.run / "config.json").exp.condition
    e1 = outcomes(args.run, "E1")
    rows = [
        compare(e1, a, b, "pooled")
        for a, b in (("cp", "vla"), ("rft", "nr"), ("cp", "rft"), ("nr", "vla"), ("sft", "vla"))
    ]
    for cond in sorted({k[0] for k in e1["vla"]}):
        rows.append(compare(e1, "cp", "vla", f"condition {cond}", lambda k, c=cond: k[0] == c))
    rows.append(compare(e1, "rft", "vla_sft", f"OOD (not {scene})", lambda k: k[0] != scene))
    e2 = outcomes(args.run, "E2")
    for task in sorted({k[2] for k in e2["vla"]}):
        rows.append(compare(e2, "rft", "vla", f"Compose {task}", lambda k, t=task: k[2] == t))
    if args.baseline is not None:
        old = outcomes(args.baseline, "E1")
        for arm in sorted(set(e1) & set(old)):
            both = {"run": e1[arm], "baseline": old[arm]}
            rows.append(compare(both, "run", "baseline", f"{arm} across runs"))
    if args.json:
        write_json(
            args.json, {"run": str(args.run), "baseline": args.baseline and str(args.baseline), "rows": rows}
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
