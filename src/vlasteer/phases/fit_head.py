"""``vlasteer fit-head --run DIR``: the improvement head ψ(o_0, task) on D_Δ, from frozen π^RFT features.

    vlasteer fit-head --run runs/x

D_Δ (``RUN/datasets/D_delta.json``, written by search) holds one row per o_0 of ℓ*'s rollouts: the episode
spec (task, condition, seed, perturbation), its context and the context's Δ̂. o_0 is rendered again from
the spec (initial states are a function of the spec), π^RFT's ``features(o_0, instruction)`` are the
inputs and Δ̂ the target of the paper's MLP head (d → 64 → 1, z-scored features, early stopping on a 20%
split of rows). Writes ``RUN/head/head.pt`` (weights and scaler) and ``RUN/head/fit.json``.

The rows of one (task, context) share its Δ̂ and have near-identical features, so the early-stopping
split's numbers (``val_mse``, ``val_pearson``, split "row") have training twins and say little. The
head is validated by context instead: ``leave_one_context_out`` in fit.json holds the Pearson r of
held-out predictions, each context scored by a head trained on the other contexts only (and stopped
early on whole contexts), over rows (``pearson``) and over per-context means (``context_pearson``).
The shipped head itself is the paper's fit on every row, unchanged by this validation.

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
from typing import TYPE_CHECKING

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

if TYPE_CHECKING:
    from vlasteer.improvement_head_config import ImprovementHeadConfig


def specs_of(rows: Sequence[dict]) -> list[EpisodeSpec]:
    return [EpisodeSpec(r["task"], r["condition"], int(r["seed"]), r["perturbation"]) for r in rows]


def rft_delta_rows(run: RunDir, rows: Sequence[dict]) -> list[dict]:
    """D_Δ relabelled: per (task, context) of ``rows``, π^RFT's closed-loop Δ̂ against the task instruction."""
    from vlasteer.phases.rundir import lfp_digest
    from vlasteer.phases.schema import parse_context

    n = run.config.head_labels.rollouts
    combos = list(dict.fromkeys((r["condition"], r["perturbation"], r["task"]) for r in rows))
    context = {(r["condition"], r["perturbation"], r["task"]): r["context"] for r in rows}
    for extra in run.config.head_labels.contexts:  # head_labels.contexts: each task's Δ̂ there too
        cond, pert = parse_context(extra)
        for task in dict.fromkeys(r["task"] for r in rows):
            if (cond, pert, task) not in context:
                combos.append((cond, pert, task))
                context[(cond, pert, task)] = f"{cond}/{pert}"
    print(
        f"fit-head: measuring π^RFT's improvement on {len(combos)} (task, context) x {n} (steered + base)",
        file=sys.stderr,
        flush=True,
    )
    digest = lfp_digest(require(run.checkpoint("rft"), "rft"))
    per_combo = paired_delta(run, "fit_head", combos, n, "fit_head", steered_prefix=f"fit_head/{digest}")
    return rft_label_rows(per_combo, context)


def rft_label_rows(per_combo: Sequence[dict], context: dict[tuple[str, str, str], str]) -> list[dict]:
    """D_Δ rows labelled with π^RFT's Δ̂: one per steered seed of each ``paired_delta`` combination.

    ``context`` maps (condition, perturbation, task) to the D_Δ context name. The label's s.e. is that of a
    difference of two independent success rates, √(p_s(1 − p_s)/n + p_b(1 − p_b)/n_base).
    """
    out = []
    for c in per_combo:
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


def context_validation(
    feats: np.ndarray, delta: np.ndarray, rows: Sequence[dict], config: ImprovementHeadConfig
) -> dict:
    """fit.json's ``leave_one_context_out`` entry: the held-out correlation, or why there is none.

    An ensemble (``head.ensemble`` > 1) is validated by its first head alone: every member would cost
    K × (number of contexts) fits (about 3 s each on the demo's 1,008 rows), more than the rest of the stage's
    head fitting. The entry says so (``head``).
    """
    from dataclasses import replace

    from vlasteer.improvement_head import leave_one_context_out

    contexts = [f"{r['task']}|{r['context']}" for r in rows]
    n = len(set(contexts))
    if n < 3:
        # one context leaves nothing to hold out; with two, each fold trains on a single context (one
        # Δ̂, nothing to rank) and the correlation is ±1 by construction
        return {"n_contexts": n, "note": f"{n} (task, context) only: a held-out correlation needs at least 3"}
    single = replace(config, ensemble=1, ensemble_spread=0.0)
    out = leave_one_context_out(feats, delta, contexts, single).to_dict()
    if config.ensemble > 1:
        out["head"] = f"the ensemble's first head (seed {config.seed}) of {config.ensemble}"
    return out


def run_fit_head(run: RunDir) -> dict:
    from vlasteer.improvement_ensemble import new_head

    t0 = time.perf_counter()
    rows = json.loads(require(run.path("datasets", "D_delta.json"), "search").read_text())["rows"]
    source = run.config.head_labels.source
    if source == "rft":
        header(
            6,
            "fit-head",
            "π^RFT's own Δ̂ on D_Δ's contexts, then the MLP head (π^RFT features of o_0)",
            rollouts=2
            * run.config.head_labels.rollouts
            * (
                len({(r["task"], r["context"]) for r in rows})
                + len(run.config.head_labels.contexts) * len({r["task"] for r in rows})
            ),
        )
        rows = rft_delta_rows(run, rows)
        write_json(run.path("datasets", "D_delta_rft.json"), {"rows": rows})
    else:
        header(6, "fit-head", f"MLP head on {len(rows)} D_Δ rows (π^RFT features of o_0)")
    if len(rows) < 2:
        raise VlasteerError(f"D_Δ has {len(rows)} rows; the head needs at least 2 (run a larger search)")
    feats = rft_features(run, specs_of(rows))
    delta = np.array([r["delta_hat"] for r in rows], dtype=np.float32)
    model = new_head(run.config.head)
    result = model.fit(feats, delta)
    model.save(run.head_path)
    loco = context_validation(feats, delta, rows, run.config.head)
    info = {
        "labels": source,
        "rows": len(rows),
        "contexts": len({(r["task"], r["context"]) for r in rows}),
        "feature_dim": int(feats.shape[1]),
        **result.to_dict(),
        "ensemble": run.config.head.ensemble,
        "ensemble_spread": run.config.head.ensemble_spread,
        "delta_hat_mean": float(delta.mean()),
        "delta_hat_std": float(delta.std()),
        "leave_one_context_out": loco,
    }
    write_json(run.path("head", "fit.json"), info)
    run.mark_finished("fit_head", time.perf_counter() - t0, head=str(run.head_path), val_mse=result.val_mse)
    if "pearson" in loco:
        held = (
            f"leave-one-context-out Pearson r {loco['pearson']:.3f} over {loco['n_rows']} rows "
            f"({loco['context_pearson']:.3f} over {loco['n_contexts']} context means)"
        )
    else:
        held = f"no leave-one-context-out r ({loco['note']})"
    print(
        f"fit-head: {held}; early-stopping split by row (has twins): val MSE {result.val_mse:.4f}, "
        f"r {result.val_pearson:.3f} on {result.n_val} rows -> {run.head_path}",
        file=sys.stderr,
    )
    return info


def main(argv: Sequence[str] | None = None) -> int:
    cfg = stage_config(argv, "vlasteer fit-head", "Fit the improvement head on D_Δ.")
    run_fit_head(open_run(cfg))
    return 0
