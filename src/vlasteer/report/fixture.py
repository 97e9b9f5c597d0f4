"""A synthetic run directory for exercising the report: E1 ... E8 plus a small episode store with frames.

    from vlasteer.report.fixture import write_fixture
    write_fixture("runs/example")                      # numbers shaped like the paper's
    write_fixture("runs/flipped", variant="flipped")   # the method loses: every claim should fail

``vlasteer report --example DIR`` writes one and renders it. The numbers are **made up** (binomial
draws around rates shaped like the paper's tables), every experiment says so in its notes, and the
report prints a banner; nothing here is a measurement. It exists so the report, its plots and its
claim rules can be tested and looked at before (and independently of) a real pipeline run, and it is
the reference for the ``series`` layout described in ``docs/report.md``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vlasteer.calibration import Confusion
from vlasteer.errors import ConfigError
from vlasteer.methods import METHODS
from vlasteer.methods import label
from vlasteer.report.fixture_media import write_media
from vlasteer.results import Cell
from vlasteer.results import Episodes
from vlasteer.results import Experiment
from vlasteer.results import Table
from vlasteer.stats.calibration import fpr_margin

EXPERIMENT_IDS = ("E1", "E2", "E3", "E4", "E5", "E6", "E7", "E8")
VARIANTS = ("paper", "flipped")
FIXTURE_NOTE = (
    "SYNTHETIC FIXTURE: these numbers are made up to exercise the report; they are not a measurement."
)

CONDITIONS = {
    "viewpoint": "LFP train env (ID)",
    "viewpoint_distractors": "ID scene, OOD distractors",
    "nominal": "OOD scene, ID distractors",
    "distractors": "OOD scene, OOD distractors",
}
E1_METHODS = ("VLA", "VLA-SFT", "Base", "SFT", "RFT", "CP")
TRAIN_TASKS = ("cube_sort", "cube_mug", "marker_block", "microwave", "can_basket", "mug_plate", "bowl_drawer")
COMPOSE_TASKS = (
    "cube_sort_swap",
    "cube_sort_reverse",
    "mug_then_cube",
    "marker_bowl",
    "yellow_mug_plate",
    "white_bowl_drawer",
)

# Success rates shaped like the paper's Table "baselines by visual perturbation" (rows: conditions).
_E1_RATES = {
    "viewpoint": (0.51, 0.61, 0.53, 0.55, 0.64, 0.64),
    "viewpoint_distractors": (0.47, 0.51, 0.46, 0.47, 0.55, 0.54),
    "nominal": (0.80, 0.76, 0.80, 0.77, 0.81, 0.83),
    "distractors": (0.70, 0.62, 0.69, 0.62, 0.69, 0.72),
}


def _draw(
    rng: np.random.Generator,
    rates: Mapping[tuple[str, int], float],
    combo: tuple[str, str, str],
    n: int,
    lengths: Mapping[str, float] | None = None,
) -> dict[tuple[str, int], Episodes]:
    """Episodes of every (arm, size) in ``rates`` on n shared seeds of one combination.

    Seed i draws one uniform shared by every arm and succeeds where it falls below the arm's rate
    (common random numbers), which is how shared seeds correlate real methods' outcomes. Lengths: a
    per-seed base length times the arm's factor in ``lengths`` (1 when absent).
    """
    u = rng.random(n)
    base = np.clip(rng.normal(150.0, 25.0, n), 40, 400)
    seeds = tuple(range(1000, 1000 + n))
    out = {}
    for (arm, size), p in rates.items():
        factor = (lengths or {}).get(arm, 1.0)
        steps = np.round(base * factor + rng.normal(0.0, 4.0, n)).astype(int)
        out[(arm, size)] = Episodes(arm, *combo, seeds, tuple(u < p), tuple(steps), size=size)
    return out


def _success_records(records: Sequence[Episodes]) -> list[dict]:
    """The per-combination success records evaluate writes beside the episodes (``series["success"]``)."""
    return [
        {
            "method": r.arm,
            "condition": r.condition,
            "perturbation": r.perturbation,
            "task": r.task,
            "successes": sum(r.success),
            "n": len(r.seeds),
            "errors": r.errors,
        }
        for r in records
    ]


def _rate(records: Sequence[Episodes]) -> Cell:
    return Cell.success_rate(sum(sum(r.success) for r in records), sum(len(r.seeds) for r in records))


NAME = {v: k for k, v in METHODS.items()}
PERTURBATIONS = ("nominal", "sood1", "sood2", "sood3", "sood4")


def e1(rng: np.random.Generator, flipped: bool, seeds: int = 10) -> Experiment:
    success: dict[str, dict[str, Cell]] = {m: {} for m in E1_METHODS}
    records: list[Episodes] = []
    factor = {"sft": 0.93, "rft": 1.08 if flipped else 0.85, "cp": 1.05 if flipped else 0.88}
    for cond, rates in _E1_RATES.items():
        by_method = dict(zip(E1_METHODS, rates, strict=False))
        if flipped:  # steering now hurts: RFT and CP trade places with VLA
            by_method = {**by_method, "RFT": rates[0] - 0.08, "CP": rates[0] - 0.05, "VLA": rates[4]}
        drawn = [
            _draw(rng, {(NAME[m], 0): p for m, p in by_method.items()}, (cond, pert, task), seeds, factor)
            for pert in PERTURBATIONS
            for task in TRAIN_TASKS
        ]
        for m in E1_METHODS:
            success[m][cond] = _rate([d[(NAME[m], 0)] for d in drawn])
        records += [r for d in drawn for r in d.values()]
    rows = tuple((c, role, *(success[m][c] for m in E1_METHODS)) for c, role in CONDITIONS.items())
    n = seeds * len(PERTURBATIONS) * len(TRAIN_TASKS)
    table = Table(
        "Success rate (%) by visual condition, pooled over tasks and semantic perturbations",
        ("Condition", "Role", *E1_METHODS),
        rows,
        caption="ID/OOD relative to the LFP's training scene (viewpoint). ± one standard error.",
    )
    return Experiment(
        "E1",
        "Baselines by visual condition",
        (table,),
        {"success": _success_records(records), "id_conditions": ["viewpoint"], "episodes": records},
        (FIXTURE_NOTE, f"{n} rollouts per cell: 7 tasks x 5 instructions x {seeds} seeds."),
    )


def e2(rng: np.random.Generator, flipped: bool, n: int = 50) -> Experiment:
    base = np.linspace(0.7, 0.05, len(COMPOSE_TASKS))
    gain = (-0.08 if flipped else 0.15) * np.ones_like(base)
    rates = {"VLA": base, "VLA-SFT": base - 0.03, "RFT": np.clip(base + gain, 0, 1)}
    drawn = {
        t: _draw(rng, {(NAME[m], 0): float(r[i]) for m, r in rates.items()}, ("nominal", "nominal", t), n)
        for i, t in enumerate(COMPOSE_TASKS)
    }
    success = {m: {t: _rate([drawn[t][(NAME[m], 0)]]) for t in COMPOSE_TASKS} for m in rates}
    table = Table(
        "Compose tasks: success rate (%) per task",
        ("Method", *COMPOSE_TASKS),
        tuple((m, *(success[m][t] for t in COMPOSE_TASKS)) for m in rates),
    )
    records = [r for d in drawn.values() for r in d.values()]
    series = {"success": _success_records(records), "episodes": records}
    return Experiment("E2", "Novel task composition", (table,), series, (FIXTURE_NOTE,))


def e3(rng: np.random.Generator, flipped: bool, n: int = 300) -> Experiment:
    settings = {"nominal": 0.0, "visual": -0.08, "semantic": -0.05}
    curves = {
        "RFT": {10: 0.60, 30: 0.64, 50: 0.67},
        "VLA-SFT": {10: 0.52, 30: 0.56, 50: 0.57},
    }
    if flipped:
        curves = {"RFT": curves["VLA-SFT"], "VLA-SFT": {k: v + 0.06 for k, v in curves["RFT"].items()}}
    where = {
        "nominal": ("viewpoint", "nominal"),
        "visual": ("nominal", "nominal"),
        "semantic": ("viewpoint", "sood2"),
    }
    drawn = {
        s: _draw(
            rng,
            {(NAME[m], k): p + off for m, c in curves.items() for k, p in c.items()},
            (*where[s], "cube_sort"),
            n,
        )
        for s, off in settings.items()
    }
    scaling = {
        m: {s: [{"rollouts": k, **_rate([drawn[s][(NAME[m], k)]]).__dict__} for k in c] for s in settings}
        for m, c in curves.items()
    }
    rows = tuple(
        (m, s, *(Cell(**{k: v for k, v in p.items() if k != "rollouts"}) for p in pts))
        for m, by in scaling.items()
        for s, pts in by.items()
    )
    table = Table(
        "Success rate (%) against successful on-policy rollouts used for fine-tuning",
        ("Method", "Setting", "10", "30", "50"),
        rows,
    )
    records = [r for d in drawn.values() for r in d.values()]
    return Experiment(
        "E3", "Data scaling", (table,), {"scaling": scaling, "episodes": records}, (FIXTURE_NOTE,)
    )


def e4(rng: np.random.Generator, flipped: bool, n: int = 2000) -> Experiment:
    alpha = 0.1
    succ = {"NR": 0.71, "RFT": 0.75, "CP": 0.76}
    if flipped:
        succ = {"NR": 0.76, "RFT": 0.73, "CP": 0.70}
    combos = [(c, pert, t) for c in CONDITIONS for pert in PERTURBATIONS[:2] for t in TRAIN_TASKS[:5]]
    rates = {("vla", 0): 0.70, **{(NAME[m], 0): p for m, p in succ.items()}}
    drawn = [_draw(rng, rates, combo, n // len(combos)) for combo in combos]
    success = {m: _rate([d[(NAME[m], 0)] for d in drawn]) for m in succ}
    # Test examples: per combination a Δ̂ and per episode a score that tracks it; CP's q̂ steers the
    # chosen share of harmful episodes (FPR 6 % at α = 0.1, or 24 % when flipped).
    deltas = rng.normal(0.05, 0.2, 100)
    scores = deltas[:, None] + rng.normal(0.0, 0.1, (100, 4))
    harmful_scores = scores[deltas < 0].ravel()
    q_hat = float(np.quantile(harmful_scores, 1 - (0.24 if flipped else 0.06)))
    examples = [
        {"combo": f"c{i}", "score": float(scores[i, j]), "delta_hat": float(deltas[i])}
        for i in range(100)
        for j in range(4)
    ]
    # Confusion counts over 400 calibration-test episodes, shaped like the paper's Table "confusion".
    helpful, harmful = 228, 172
    rates = {"RFT": (0.70, 0.39), "CP": (0.68, 0.09 if not flipped else 0.24)}
    confusion = {}
    for m, (tpr, fpr) in rates.items():
        tp = int(rng.binomial(helpful, tpr))
        fp = int(rng.binomial(harmful, fpr))
        c = Confusion(tp=tp, fp=fp, tn=harmful - fp, fn=helpful - tp)
        confusion[m] = c.to_dict()
    sweep = []  # laid out as vlasteer.stats.calibration.GroupedSweepRow, as evaluate writes it
    for a in np.arange(0.05, 0.401, 0.05):
        level = a * (1.9 if flipped else 0.92)
        fprs = np.clip(rng.normal(level, 0.02 + 0.05 * a, size=5), 0, 1)
        sweep.append(
            {
                "alpha": round(float(a), 2),
                "fpr_mean": float(fprs.mean()),
                "fpr_sd": float(fprs.std(ddof=1)),
                "fpr_min": float(fprs.min()),
                "fpr_max": float(fprs.max()),
                "fpr_margin": fpr_margin(float(a), 400.0, 400.0),
                "tpr_mean": float(min(1.0, 0.45 + 1.2 * a)),
                "refusal_mean": float(max(0.0, 0.75 - a)),
                "m_test_groups": 400.0,
                "m_cal_groups": 400.0,
                "n_splits": 5,
                "never_steers": 0,
            }
        )

    keys = ("accuracy", "tpr", "fpr", "tnr", "fnr", "refusal_rate")
    conf_rows = [(m, *(c[k] for k in keys)) for m, c in confusion.items()]
    fpr = {"NR": 1.0, **{m: r[3] for m, r in zip(confusion, conf_rows, strict=False)}}
    tables = (
        Table(
            "Success with and without refusal (%)",
            ("Method", "Success", "FPR"),
            tuple((m, success[m], fpr[m]) for m in success),
        ),
        Table(
            f"Confusion matrix of the language interventions (α = {alpha})",
            ("Method", "Accuracy", "TPR", "FPR", "TNR", "FNR", "Refusal rate"),
            tuple(conf_rows),
        ),
        Table(
            "α sweep over 5 calibration/test splits by combination",
            ("Target α", "Empirical FPR", "FPR sd", "margin", "TPR", "Refusal rate"),
            tuple(
                (
                    f"{r['alpha']:.2f}",
                    r["fpr_mean"],
                    r["fpr_sd"],
                    r["fpr_margin"],
                    r["tpr_mean"],
                    r["refusal_mean"],
                )
                for r in sweep
            ),
        ),
    )
    series = {
        "success": success,
        "fpr": fpr,
        "confusion": confusion,
        "alpha_sweep": sweep,
        "alpha": alpha,
        "q_hat": q_hat,
        "test_examples": examples,
        "episodes": [r for d in drawn for r in d.values()],
    }
    return Experiment("E4", "Refusal and conformal calibration", tables, series, (FIXTURE_NOTE,))


def e5(rng: np.random.Generator, flipped: bool, n: int = 2000) -> Experiment:
    rates = {"open_loop": 0.713, "phrase": 0.704, "trajectory": 0.75}
    if flipped:
        rates = {"open_loop": 0.75, "phrase": 0.74, "trajectory": 0.70}
    refusal = {"open_loop": 0.435, "phrase": 0.459, "trajectory": 0.434}
    combos = [(c, "nominal", t) for c in CONDITIONS for t in TRAIN_TASKS[:5]]
    drawn = [_draw(rng, {(k, 0): p for k, p in rates.items()}, combo, n // len(combos)) for combo in combos]
    success = {k: _rate([d[(k, 0)] for d in drawn]) for k in rates}
    labels = {"open_loop": "OL (static rewrite)", "phrase": "Phrase (CL)", "trajectory": "Traj. (CL)"}
    table = Table(
        "Search ablations: success and refusal rate (%)",
        ("Method", "SR", "Refusal"),
        tuple((labels[k], success[k], refusal[k]) for k in rates),
        caption="OL: open loop; CL: closed loop.",
    )
    return Experiment(
        "E5",
        "Search ablations",
        (table,),
        {"success": success, "refusal": refusal, "episodes": [r for d in drawn for r in d.values()]},
        (FIXTURE_NOTE,),
    )


def e6(rng: np.random.Generator) -> Experiment:
    rows = [
        {"config": "VLA only", "mode": "sync", "vla_ms": 6.1, "lfp_ms": 0.0},
        {"config": "VLA ∘ LFP", "mode": "sync", "vla_ms": 6.4, "lfp_ms": 21.0},
        {"config": "VLA ∘ LFP", "mode": "async", "vla_ms": 6.5, "lfp_ms": 1.2},
    ]
    for r in rows:
        r["vla_ms_se"] = float(abs(rng.normal(0.15, 0.03)))
        r["lfp_ms_se"] = float(abs(rng.normal(0.4, 0.1))) if r["lfp_ms"] else 0.0
        r["total_ms"] = r["vla_ms"] + r["lfp_ms"]
        r["total_ms_se"] = math.hypot(r["vla_ms_se"], r["lfp_ms_se"])
        r["replan_hz"] = 1000.0 / r["total_ms"]
        r["n"] = 50
    table = Table(
        "Latency per replanning step (ms)",
        ("Config", "VLA (ms)", "LFP (ms)", "Total (ms)", "Replan Hz"),
        tuple(
            (
                f"{r['config']} ({r['mode']})",
                Cell(r["vla_ms"], r["vla_ms_se"], 50),
                Cell(r["lfp_ms"], r["lfp_ms_se"], 50) if r["lfp_ms"] else "—",
                Cell(r["total_ms"], r["total_ms_se"], 50),
                round(r["replan_hz"], 1),
            )
            for r in rows
        ),
        percent=False,
        caption="50 replanning steps; each covers 5 control steps at 20 Hz.",
    )
    return Experiment("E6", "Inference latency", (table,), {"latency": rows}, (FIXTURE_NOTE,))


def e7(rng: np.random.Generator, flipped: bool) -> Experiment:
    methods = ("vla", "sft", "rft")
    records, length = [], {label(m): {} for m in methods}
    for i, cond in enumerate(CONDITIONS):
        base = 140.0 + 15 * i
        means = {"vla": base, "sft": base * 0.93, "rft": base * (1.08 if flipped else 0.85)}
        for m in methods:
            x = np.round(rng.normal(means[m], 20.0, size=40)).astype(int)
            records.append({"method": m, "condition": cond, "lengths": x.tolist()})
            length[label(m)][cond] = Cell(float(x.mean()), float(x.std(ddof=1) / math.sqrt(40)), 40)
    table = Table(
        "Mean length of successful trajectories (control steps), nominal instruction",
        ("Condition", *length),
        tuple((c, *(length[m][c] for m in length)) for c in CONDITIONS),
        percent=False,
    )
    return Experiment("E7", "Successful trajectory length", (table,), {"lengths": records}, (FIXTURE_NOTE,))


def e8(rng: np.random.Generator) -> Experiment:
    points = []
    for scenario, hit_sh, hit_lucb in (("wide", 0.80, 0.80), ("narrow", 0.55, 0.57)):
        points.append(
            {
                "scenario": scenario,
                "method": "successive halving",
                "spent": 1000.0,
                "spent_se": 0.0,
                "hit": hit_sh,
            }
        )
        points.append(
            {
                "scenario": scenario,
                "method": "successive halving (half budget)",
                "spent": 496.0,
                "spent_se": 0.0,
                "hit": hit_sh - 0.05,
            }
        )
        points.append(
            {
                "scenario": scenario,
                "method": "lucb (adaptive)",
                "spent": float(rng.normal(470, 10)),
                "spent_se": 4.0,
                "hit": hit_lucb,
            }
        )
    for p in points:
        p["hit_se"] = math.sqrt(p["hit"] * (1 - p["hit"]) / 300)
    table = Table(
        "Rollouts spent against P(best candidate chosen), 16 candidates, 300 repetitions",
        ("Method", "Scenario", "Rollouts", "P(best)"),
        tuple(
            (
                p["method"],
                p["scenario"],
                Cell(p["spent"], p["spent_se"], 300),
                Cell(p["hit"], p["hit_se"], 300),
            )
            for p in points
        ),
        percent=False,
    )
    return Experiment("E8", "Search efficiency", (table,), {"synthetic": points}, (FIXTURE_NOTE,))


def write_fixture(
    run_dir: str | Path,
    *,
    variant: str = "paper",
    experiments: Sequence[str] = EXPERIMENT_IDS,
    media: bool = True,
    seed: int = 0,
) -> Path:
    """Write ``<run_dir>/metrics/E*.json`` (the chosen ``experiments``) and, with ``media``, a store."""
    if variant not in VARIANTS:
        raise ConfigError(f"variant must be one of {VARIANTS}, got {variant!r}")
    unknown = set(experiments) - set(EXPERIMENT_IDS)
    if unknown:
        raise ConfigError(f"experiments must be among {EXPERIMENT_IDS}, got {sorted(unknown)}")
    run_dir = Path(run_dir)
    rng = np.random.default_rng(seed)
    flipped = variant == "flipped"
    builders = {
        "E1": lambda: e1(rng, flipped),
        "E2": lambda: e2(rng, flipped),
        "E3": lambda: e3(rng, flipped),
        "E4": lambda: e4(rng, flipped),
        "E5": lambda: e5(rng, flipped),
        "E6": lambda: e6(rng),
        "E7": lambda: e7(rng, flipped),
        "E8": lambda: e8(rng),
    }
    for eid in experiments:
        builders[eid]().save(run_dir)
    if media:
        write_media(run_dir, rng)
    (run_dir / "FIXTURE").write_text(FIXTURE_NOTE + "\n")
    return run_dir
