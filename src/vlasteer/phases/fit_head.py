"""``vlasteer fit-head --run DIR``: the improvement head ψ(o_0, task) on D_Δ, from frozen π^RFT features.

    vlasteer fit-head --run runs/x

D_Δ (``RUN/datasets/D_delta.json``, written by search) holds one row per o_0 of ℓ*'s rollouts: the episode
spec (task, condition, seed, perturbation), its context and the context's Δ̂. o_0 is rendered again from
the spec (initial states are a function of the spec), π^RFT's ``features(o_0, instruction)`` are the
inputs and Δ̂ the target of the paper's MLP head (d → 64 → 1, z-scored features, early stopping on a 20%
split). Writes ``RUN/head/head.pt`` (weights and scaler) and ``RUN/head/fit.json`` (validation MSE and
the correlation of predicted with observed Δ̂).

With ``head_labels.source = rft`` the targets are π^RFT's own improvement instead: per (task, context) of
D_Δ, ``head_labels.rollouts`` π^RFT closed-loop rollouts against as many independent base rollouts, on
fresh seeds (the fit_head seed block), the estimate calibration makes on held-out combinations. One row per
o_0 of π^RFT's rollouts goes to ``RUN/datasets/D_delta_rft.json``. The steered jobs are named after π^RFT's
training summary, so a retrained π^RFT is measured again; the base rollouts are shared.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence

import numpy as np

from vlasteer.config import write_json
from vlasteer.environment import EpisodeSpec
from vlasteer.errors import VlasteerError
from vlasteer.phases.improvement import paired_delta
from vlasteer.phases.improvement import rft_features
from vlasteer.phases.rundir import RunDir
from vlasteer.phases.rundir import header
from vlasteer.phases.rundir import open_run
from vlasteer.phases.rundir import require
from vlasteer.phases.rundir import stage_config


def specs_of(rows: Sequence[dict]) -> list[EpisodeSpec]:
    return [EpisodeSpec(r["task"], r["condition"], int(r["seed"]), r["perturbation"]) for r in rows]


def rft_delta_rows(run: RunDir, rows: Sequence[dict]) -> list[dict]:
    """D_Δ relabelled: per (task, context) of ``rows``, π^RFT's closed-loop Δ̂ against the task instruction."""
    from vlasteer.phases.rundir import lfp_digest

    n = run.config.head_labels.rollouts
    combos = list(dict.fromkeys((r["condition"], r["perturbation"], r["task"]) for r in rows))
    context = {(r["condition"], r["perturbation"], r["task"]): r["context"] for r in rows}
    print(
        f"fit-head: measuring π^RFT's improvement on {len(combos)} (task, context) x {n} (steered + base)",
        file=sys.stderr,
        flush=True,
    )
    digest = lfp_digest(require(run.checkpoint("rft"), "rft"))
    out = []
    for c in paired_delta(run, "fit_head", combos, n, "fit_head", steered_prefix=f"fit_head/{digest}"):
        if not np.isfinite(c["delta_hat"]):
            continue  # every rollout of an arm failed to run: no estimate, no rows
        p_s, p_b = c["steered_success"], c["base_success"]
        se = float(np.sqrt(p_s * (1 - p_s) / c["n"] + p_b * (1 - p_b) / c["n_base"]))
        key = (c["condition"], c["perturbation"], c["task"])
        out.extend(
            {
                "task": c["task"],
                "condition": c["condition"],
                "perturbation": c["perturbation"],
                "seed": seed,
                "context": context[key],
                "delta_hat": c["delta_hat"],
                "delta_se": se,
            }
            for seed in c["seeds"]
        )
    return out


def run_fit_head(run: RunDir) -> dict:
    from vlasteer.improvement_head import MLPImprovementHead

    t0 = time.perf_counter()
    rows = json.loads(require(run.path("datasets", "D_delta.json"), "search").read_text())["rows"]
    source = run.config.head_labels.source
    if source == "rft":
        header(
            6,
            "fit-head",
            "π^RFT's own Δ̂ on D_Δ's contexts, then the MLP head (π^RFT features of o_0)",
            rollouts=2 * run.config.head_labels.rollouts * len({(r["task"], r["context"]) for r in rows}),
        )
        rows = rft_delta_rows(run, rows)
        write_json(run.path("datasets", "D_delta_rft.json"), {"rows": rows})
    else:
        header(6, "fit-head", f"MLP head on {len(rows)} D_Δ rows (π^RFT features of o_0)")
    if len(rows) < 2:
        raise VlasteerError(f"D_Δ has {len(rows)} rows; the head needs at least 2 (run a larger search)")
    feats = rft_features(run, specs_of(rows))
    delta = np.array([r["delta_hat"] for r in rows], dtype=np.float32)
    model = MLPImprovementHead(run.config.head)
    result = model.fit(feats, delta)
    model.save(run.head_path)
    info = {
        "labels": source,
        "rows": len(rows),
        "contexts": len({(r["task"], r["context"]) for r in rows}),
        "feature_dim": int(feats.shape[1]),
        **result.to_dict(),
        "delta_hat_mean": float(delta.mean()),
        "delta_hat_std": float(delta.std()),
    }
    write_json(run.path("head", "fit.json"), info)
    run.mark_finished("fit_head", time.perf_counter() - t0, head=str(run.head_path), val_mse=result.val_mse)
    print(
        f"fit-head: val MSE {result.val_mse:.4f}, Pearson r {result.val_pearson:.3f} on {result.n_val} rows "
        f"-> {run.head_path}",
        file=sys.stderr,
    )
    return info


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(argv, "vlasteer fit-head", "Fit the improvement head on D_Δ.")
    run_fit_head(open_run(cfg))
    return 0
