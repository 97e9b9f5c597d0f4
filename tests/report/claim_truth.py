"""Each claim's verdict computed again here, from the stored episodes, without the report's code.

The tests compare the report's verdicts with these. Only the normal interval is written out (every
comparison in the tests pairs at least 30 episodes, where the report uses it too), and the pairing is
done by (condition, perturbation, task, seed) keys, not through ``report/pairs.py``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

Z2 = 1.959963984540054
"""Two-sided 95 %: the normal quantile at 0.975."""
Z1 = 1.6448536269514722
"""One-sided 95 %: the normal quantile at 0.95."""


def diffs(records, a, b, where=lambda r: True, value="success", both_succeeded=False, sizes=(0, 0)):
    """Per-episode a − b on the keys both arms ran (records: ``Episodes``)."""
    side = {}
    for r in records:
        if not where(r):
            continue
        for name, size, tag in ((a, sizes[0], "a"), (b, sizes[1], "b")):
            if r.arm == name and r.size == size:
                for i, s in enumerate(r.seeds):
                    side.setdefault((r.condition, r.perturbation, r.task, s), {})[tag] = (
                        r.success[i],
                        r.length[i],
                    )
    out = []
    for got in side.values():
        if set(got) != {"a", "b"}:
            continue
        (sa, la), (sb, lb) = got["a"], got["b"]
        if both_succeeded and not (sa and sb):
            continue
        out.append((la - lb) if value == "length" else (float(sa) - float(sb)))
    return np.array(out, dtype=float)


def normal(d, z):
    half = z * d.std(ddof=1) / math.sqrt(d.size)
    return d.mean() - half, d.mean() + half


def three(lo, hi, bound, greater=True):
    if greater:
        return "held" if lo > bound else "contradicted" if hi < bound else "not resolved"
    return "held" if hi < bound else "contradicted" if lo > bound else "not resolved"


def beats(d):
    if d.size < 2:
        return "not measured"
    if d.size < 30:
        return None  # the report uses the bootstrap there, which is not written out here
    lo, hi = normal(d, Z2)
    return three(lo, hi, 0.0)


def at_least(d, margin):
    if d.size < 2:
        return "not measured"
    if d.size < 30:
        return None
    lo, hi = normal(d, Z1)
    return three(lo, hi, -margin)


def expected(exps, scaling_margin=0.05, fpr_margin=0.05):
    """claim id -> verdict for the claims whose experiments are in ``exps`` (None: below 30 pairs)."""
    out = {}
    e1 = exps.get("E1")
    if e1 is not None:
        recs = e1.series.get("episodes", [])
        ids = set(e1.series["id_conditions"])
        for rival, tag in (("vla", "vla"), ("vla_sft", "vla-sft")):
            out[f"Q1-id-{tag}"] = beats(diffs(recs, "rft", rival, lambda r: r.condition in ids))
            out[f"Q1-ood-{tag}"] = beats(diffs(recs, "rft", rival, lambda r: r.condition not in ids))
        out["Q3-length"] = beats(diffs(recs, "vla", "rft", value="length", both_succeeded=True))
    e2 = exps.get("E2")
    if e2 is not None:
        out["Q1-compose"] = beats(diffs(e2.series.get("episodes", []), "rft", "vla"))
    e3 = exps.get("E3")
    if e3 is not None:
        recs = e3.series.get("episodes", [])
        lo = min(r.size for r in recs if r.arm == "rft")
        hi = max(r.size for r in recs if r.arm == "vla_sft")
        out["Q1-scaling"] = at_least(diffs(recs, "rft", "vla_sft", sizes=(lo, hi)), scaling_margin)
    e4 = exps.get("E4")
    if e4 is not None:
        recs = e4.series.get("episodes", [])
        out["Q2-refusal"] = beats(diffs(recs, "rft", "nr"))
        out["Q2-conformal"] = beats(diffs(recs, "cp", "rft"))
        alpha, q = e4.series["alpha"], float(e4.series["q_hat"])
        per_combo = {}
        for r in e4.series["test_examples"]:
            if r["delta_hat"] < 0:
                per_combo.setdefault(r["combo"], []).append(float(r["score"] >= q))
        f = np.array([np.mean(v) for v in per_combo.values()]) - alpha
        lo, hi = normal(f, Z1)
        out["Q2-fpr"] = three(lo, hi, fpr_margin, greater=False)
        pts = sorted(e4.series["alpha_sweep"], key=lambda p: p["alpha"])
        means = [p["fpr_mean"] for p in pts]
        rising = all(b > a for a, b in itertools.pairwise(means))  # ρ = 1 when strictly rising
        bound = [p["alpha"] + fpr_margin for p in pts]
        above = any(p["fpr_mean"] - p["fpr_margin"] > x for p, x in zip(pts, bound, strict=True))
        within = all(p["fpr_mean"] + p["fpr_margin"] <= x for p, x in zip(pts, bound, strict=True))
        assert rising or above, "claim_truth handles only sweeps that rise strictly or cross the bound"
        out["Q2-track"] = "contradicted" if above else "held" if within else "not resolved"
    e5 = exps.get("E5")
    if e5 is not None:
        recs = e5.series.get("episodes", [])
        out["Q3-open-loop"] = beats(diffs(recs, "trajectory", "open_loop"))
        out["Q3-phrase"] = beats(diffs(recs, "trajectory", "phrase"))
    return out
