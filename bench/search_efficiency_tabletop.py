"""Experiment E8 on the tabletop: successive halving against adaptive best-arm search on real rollouts.

Usage:
    # build the outcome pools (resumable: a rerun rolls out only the candidates not yet cached), then analyse
    OMP_NUM_THREADS=1 nice -n 5 .venv/bin/python bench/search_efficiency_tabletop.py \
        --pools runs/e8_tabletop/pools.npz --json docs/results/search_efficiency_tabletop.json \
        --plot docs/results/search_efficiency_tabletop.png
    # re-run only the analysis on cached pools (instant; fails if a pool is missing)
    ... --analysis-only
    # the paper's N = 16 rewrites (needs larger pools: see the pool check below)
    ... --candidates 16 --pool-rollouts 250

Problems. Each problem is one (task, context) of the built-in tabletop. Its seed sequence is the
oracle subtask sequence of the task: the prompts ``OracleSubtasks`` gave the VLA, replan step by replan
step, in the first successful closed-loop rollout from the problem's seed-sequence seeds. The SFT LFP is
trained on oracle narration (the narrator reads the same simulator subtask), so this is the sequence a
perfectly trained π^SFT would narrate; the search phase gets its seed from one π^SFT rollout instead.
The candidates are the seed plus N trajectory-level rewrites from ``GrammarPerturber``, exactly as
``phases/search.py`` builds them.

Outcome pools. Every candidate gets ``pool_rollouts`` episodes with ``OpenLoopSequence`` and
``truth_rollouts`` more on disjoint seeds; the base arm (the task instruction, for Δ) gets the same on
seeds of its own. As in the search phase, rollout i of every candidate starts from the same seed (common
initial states across candidates) and the base arm's seeds are ``BASE_OFFSET`` above. All seeds lie in
a block at ``E8_SEED_SPACE`` (3·10⁹), far above every pipeline stage's block (``phases/rundir.py``
``stage_seed``: about 10⁶·(2 + run seed)) and the VLA's training seeds. The truth pool estimates each
arm's true success rate (mean ± s.e.); the true best is its argmax, and whether it is separated from the
runner-up by more than 2 paired standard errors is reported. Pools are cached in one .npz, written
after each (problem, arm, pool|truth) group finishes.

Repeated searches. Each of ``reps`` repetitions draws, per arm, a random order of that arm's pool (no
rollout twice within a search) and runs every method on it: rollout i of an arm in that repetition is
``pool[arm][order[i]]``, for every method alike (common random numbers). With ``paired_arms`` (the
default) all candidates share one order, so rollout i of every candidate starts from the same initial
state, as in the search phase; the base arm has its own order. Methods: successive halving with the
demo's and the paper's allocation (G scaled to the number of candidates), SH at half the paper's
budget, and LUCB / successive elimination at several δ. Reported per problem and pooled: candidate
rollouts spent, rounds, P(true best), P(within ε = 0.05 of the best), regret against the truth, and the
winner's-curse bias of the chosen arm's Δ̂ against its true Δ, all ± s.e. over repetitions (an arm
tied with the truth's best counts as the best). These s.e. are the search-to-search spread given the
pools: they include neither the truth pool's own uncertainty nor the luck of the one pool draw per arm,
which a method that reads most of a pool (successive halving's kept arms read 100 of it) inherits
almost entirely. Use pools several times larger than any method's per-arm spend to shrink that.

The experiment lives in ``vlasteer.phases.search_pools`` (problems, seeds, pools) and
``vlasteer.phases.search_replay`` (replayed searches, analysis, plot, JSON record); this script is its CLI.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

from vlasteer.config import parse
from vlasteer.config import write_json
from vlasteer.phases.search_pools import TabletopSearchArgs
from vlasteer.phases.search_replay import e8_tabletop
from vlasteer.phases.search_replay import e8_tabletop_record
from vlasteer.phases.search_replay_plot import plot


def _print(result: Mapping[str, Any], args: TabletopSearchArgs) -> None:
    for p in result["problems"]:
        truth = "  ".join(f"{a}={v['mean']:.2f}" for a, v in p["truth"].items())
        print(
            f"{p['problem']}: base {p['truth_base']['mean']:.2f}±{p['truth_base']['se']:.2f}; truth {truth}; best "
            f"{p['true_best']} by {p['gap']:+.3f}±{p['gap_se']:.3f} over {p['runner_up']} "
            f"({'separated' if p['separated'] else 'NOT separated'} at 2 s.e.)"
        )
    header = (
        f"{'problem':28s} {'method':44s} {'rollouts':>9s} {'rounds':>6s} {'P(best)':>13s} {'P(eps-good)':>13s} "
        f"{'regret':>15s} {'Δ̂ bias':>15s}"
    )
    print("\n" + header + "\n" + "-" * len(header))
    for r in result["rows"]:
        print(
            f"{r['problem']:28s} {r['method']:44s} {r['spent']:9.0f} {r['rounds']:6.1f} "
            f"{r['hit']:6.3f}±{r['hit_se']:.3f} {r['good']:6.3f}±{r['good_se']:.3f} "
            f"{r['regret']:7.4f}±{r['regret_se']:.4f} {r['bias']:+7.4f}±{r['bias_se']:.4f}"
        )
    mm = result["main_measure"]
    print(
        f"\nmain quality measure: {'P(true best)' if mm == 'hit' else f'P(within {args.epsilon_good} of the best)'}"
    )
    for m, v in result["verdicts"].items():
        q = v[f"{mm}_diff"]
        print(
            f"{m:44s} rollouts {v['rollout_ratio']:.2f}x SH; {mm} diff {q[0]:+.3f}±{q[1]:.3f}; regret diff "
            f"{v['regret_diff'][0]:+.4f}±{v['regret_diff'][1]:.4f}; target {'MET' if v['met'] else 'NOT met'}"
        )


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(
        TabletopSearchArgs,
        argv,
        prog="bench/search_efficiency_tabletop.py",
        description=__doc__.split("\n\n")[0],
    )
    result = e8_tabletop(args, progress=lambda s: print(s, file=sys.stderr))
    build, elapsed = result.pop("pool_build"), result.pop("elapsed_s")
    _print(result, args)
    if args.fresh_draw:
        print(f"\nfresh-draw check ({args.fresh_draw} simulated draws per arm at the measured rates):")
        for r in (r for r in result["fresh_draw"]["rows"] if r["problem"] == "all"):
            print(
                f"{r['method']:44s} {r['spent']:6.0f} rollouts  P(eps-good) {r['good']:.3f}±{r['good_se']:.3f}  "
                f"regret {r['regret']:.4f}±{r['regret_se']:.4f}"
            )
        for m, v in result["fresh_draw"]["verdicts"].items():
            print(
                f"{m:44s} good diff {v['good_diff'][0]:+.3f}±{v['good_diff'][1]:.3f}; target {'MET' if v['met'] else 'NOT met'}"
            )
    if args.plot:
        plot(
            result["rows"],
            args.plot,
            main_measure=result["main_measure"],
            title=f"E8 on the tabletop ({args.context}): {len(result['problems'])} problems x {args.candidates + 1} candidates, "
            f"{args.reps} searches each",
        )
    if args.json:
        write_json(args.json, e8_tabletop_record(args, {**result, "pool_build": build, "elapsed_s": elapsed}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
