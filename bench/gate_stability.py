"""How much do q̂ and CP − VLA depend on the head's seed and on the draw of D_cal? A finished run, no rollouts.

    OMP_NUM_THREADS=1 .venv/bin/python bench/gate_stability.py --run runs/demo-dev \
        --json docs/results/gate_stability_development.json

On a finished run (development or evaluation block), with π^RFT's features of o_0 computed once:
- ``shipped``: the run's own head and threshold, replayed on E1 (``phases/gate_replay.py``); its CP
  outcomes must equal the stored π^CP episodes, and the bench stops if they do not;
- ``single head``: ``--seeds`` of the paper's heads refitted on the same labels, each with its own seed;
- ``ensemble``: ``--ensemble-draws`` ensembles of ``--ensemble`` heads on disjoint seeds, scored
  mean − ``--spread`` × sd (``improvement_ensemble``: a score that falls where the heads disagree);
- ``D_cal draw``: ``--draws`` bootstrap resamples of D_cal's combinations (a combination's rows stay
  together: they share one Δ̂), scored by the run's head.

Each is calibrated by the run's own rule (``calibrate``: α, method, per task) and replayed on E1's
training tasks: q̂, the steering rate, and CP − VLA and CP − RFT as paired differences with their 95 %
intervals and verdicts. A sealed run is refused: its numbers are reported, never compared to choose by.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from vlasteer.config import write_json
from vlasteer.phases.calibrate import fit_threshold
from vlasteer.phases.gate_replay import e1_pairs
from vlasteer.phases.gate_replay import gate_outcome
from vlasteer.phases.gate_replay import head_data
from vlasteer.phases.gate_replay import replay
from vlasteer.phases.improvement import rft_features
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.snapshot import load_snapshot


def _stats(outcomes: list[dict]) -> dict:
    q = np.array([o["q_hat"] for o in outcomes], dtype=float)
    cp = np.array([o["cp_minus_vla"]["mean"] for o in outcomes])
    rft = np.array([o["rft_minus_vla"]["mean"] for o in outcomes])
    held = sum(o["cp_minus_vla"]["verdict"] == "held" for o in outcomes)
    return {
        "n": len(outcomes),
        "q_hat_quantiles_5_50_95": [float(np.nanquantile(q, v)) for v in (0.05, 0.5, 0.95)],
        "never_steers": int(sum(o["steer_rate"] == 0.0 for o in outcomes)),
        "cp_minus_vla_quantiles_5_50_95": [float(np.quantile(cp, v)) for v in (0.05, 0.5, 0.95)],
        "rft_minus_vla_quantiles_5_50_95": [float(np.quantile(rft, v)) for v in (0.05, 0.5, 0.95)],
        "cp_minus_vla_held": int(held),
        "cp_minus_rft_contradicted": int(
            sum(o["cp_minus_rft"]["verdict"] == "contradicted" for o in outcomes)
        ),
    }


def main() -> int:
    from vlasteer.improvement_ensemble import load_head
    from vlasteer.improvement_ensemble import new_head

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a finished run directory (through evaluate)")
    ap.add_argument("--seeds", type=int, default=30, help="single heads refitted, each with its own seed")
    ap.add_argument("--ensemble", type=int, default=5, help="heads per ensemble")
    ap.add_argument("--spread", type=float, default=2.0, help="ensemble score: mean - SPREAD x sd")
    ap.add_argument("--ensemble-draws", type=int, default=6, help="ensembles refitted, on disjoint seeds")
    ap.add_argument("--draws", type=int, default=200, help="bootstrap draws of D_cal's combinations")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    if min(args.seeds, args.draws, args.ensemble_draws) < 1 or args.ensemble < 2 or args.spread < 0:
        ap.error(
            "--seeds, --draws and --ensemble-draws need at least 1, --ensemble at least 2, --spread >= 0"
        )
    cfg = replace(load_snapshot(args.run / "config.json"), run=args.run)
    if cfg.seed_block == "sealed":
        ap.error(
            f"{args.run} is a sealed run: its gate is reported as it ran, not compared against variants "
            "(use a development run to choose by)"
        )
    run = RunDir(cfg)
    t0 = time.perf_counter()
    episodes = run.store.episodes()  # read once: the E1 pairs and the stored π^CP both come from it
    pairs = e1_pairs(run, episodes)
    features = lambda specs: rft_features(run, specs)  # noqa: E731
    data = head_data(run, features)
    e1_feats = features(list(pairs.specs))
    print(
        f"features: {len(data.delta)} label rows, {len(data.cal_rows)} D_cal rows, {len(pairs.specs)} E1 "
        f"episodes ({time.perf_counter() - t0:.0f} s)",
        file=sys.stderr,
    )
    cal_delta = np.array([r["delta_hat"] for r in data.cal_rows])
    shipped = load_head(run.head_path)

    def outcome(cal_scores, e1_scores, rows=data.cal_rows):
        """Calibrate ψ by the run's rule, replay CP on E1; RFT is the same ψ against 0."""
        threshold, _ = fit_threshold(cfg.calibrate, np.asarray(cal_scores), rows)
        return gate_outcome(pairs, np.asarray(e1_scores), threshold, e1_scores).to_dict()

    # the shipped gate, replayed, must be the stored π^CP
    from vlasteer.thresholds import load_threshold

    threshold = load_threshold(run.threshold_path)
    own = gate_outcome(pairs, pairs.psi, threshold, pairs.psi)
    stored = _stored_cp(episodes, pairs)
    replayed = replay(pairs, threshold.steer(pairs.psi, [s.task for s in pairs.specs]))
    if stored is not None and not np.array_equal(stored, replayed):
        raise SystemExit(
            f"the replayed π^CP differs from the stored one on {int(np.sum(stored != replayed))} of "
            f"{len(stored)} episodes: a steered episode is not π^NR's here, so this bench cannot replay gates"
        )
    results: dict = {"run": str(args.run), "seed_block": cfg.seed_block, "shipped": own.to_dict()}

    def refit(head_config, seed):
        h = new_head(replace(head_config, seed=seed))
        h.fit(data.features, data.delta)
        return outcome(h.predict(data.cal_features), h.predict(e1_feats))

    single = replace(cfg.head, ensemble=1, ensemble_spread=0.0)
    ensemble = replace(cfg.head, ensemble=args.ensemble, ensemble_spread=args.spread)
    # seeds 1000 + ...: none is the run's own head's; an ensemble draw takes K consecutive ones, disjoint
    singles = [refit(single, 1000 + s) for s in range(args.seeds)]
    ensembles = [refit(ensemble, 2000 + d * args.ensemble) for d in range(args.ensemble_draws)]
    results["single_head"] = {"summary": _stats(singles), "outcomes": singles}
    results["ensemble"] = {
        "members": args.ensemble,
        "spread": args.spread,
        "summary": _stats(ensembles),
        "outcomes": ensembles,
    }

    cal_scores = shipped.predict(data.cal_features)
    combos: dict[tuple, list[int]] = {}
    for i, r in enumerate(data.cal_rows):
        combos.setdefault((r["condition"], r["perturbation"], r["task"]), []).append(i)
    keys = list(combos)
    rng = np.random.default_rng(0)
    draw_outcomes = []
    for _ in range(args.draws):
        idx = np.concatenate([combos[keys[j]] for j in rng.integers(0, len(keys), len(keys))])
        rows = [data.cal_rows[i] for i in idx]
        draw_outcomes.append(outcome(cal_scores[idx], pairs.psi, rows=rows))
    results["dcal_draw"] = {"summary": _stats(draw_outcomes), "combinations": len(keys)}
    results["harmful_rows_by_condition"] = _harmful_by_condition(
        data.cal_rows, cal_scores, cal_delta, own.q_hat
    )
    results["seconds"] = time.perf_counter() - t0
    _print(results)
    if args.json:
        write_json(args.json, results)
    return 0


def _stored_cp(df, pairs) -> np.ndarray | None:
    cp = df[df["job"].str.startswith("eval/cp/")].set_index(["task", "condition", "perturbation", "seed"])
    keys = [(s.task, s.condition, s.perturbation, s.seed) for s in pairs.specs]
    if not all(k in cp.index for k in keys):
        return None
    return cp.loc[keys, "success"].to_numpy(dtype=float)


def _harmful_by_condition(rows, scores, delta, q_hat) -> dict:
    out = {}
    for cond in sorted({r["condition"] for r in rows}):
        m = np.array([r["condition"] == cond for r in rows]) & (delta < 0)
        out[cond] = {"harmful_rows": int(m.sum()), "above_q_hat": int(np.sum(scores[m] >= q_hat))}
    return out


def _print(r: dict) -> None:
    def line(name: str, o: dict) -> str:
        d = o["cp_minus_vla"]
        return (
            f"{name:22s} q̂ {o['q_hat']:+.3f}  steers {o['steer_rate']:.2f}  CP − VLA "
            f"{100 * d['mean']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}] {d['verdict']}"
        )

    print(line("shipped", r["shipped"]))
    for i, o in enumerate(r["ensemble"]["outcomes"], start=1):
        print(line(f"ensemble {i}", o))
    for name in ("single_head", "ensemble", "dcal_draw"):
        s = r[name]["summary"]
        q, c = s["q_hat_quantiles_5_50_95"], s["cp_minus_vla_quantiles_5_50_95"]
        print(
            f"{name}: q̂ 5/50/95 % {q[0]:+.3f} {q[1]:+.3f} {q[2]:+.3f}; CP − VLA {100 * c[0]:+.1f} "
            f"{100 * c[1]:+.1f} {100 * c[2]:+.1f} pp; held in {s['cp_minus_vla_held']} of {s['n']}; "
            f"CP − RFT contradicted in {s['cp_minus_rft_contradicted']}; never steers in {s['never_steers']}"
        )


if __name__ == "__main__":
    sys.exit(main())
