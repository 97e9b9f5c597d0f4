"""E8, search efficiency: this run's searches, and the shipped benchmark comparisons of allocation methods.

The benchmark results (``bench/search_efficiency.py`` and ``bench/search_efficiency_tabletop.py``) ship
as package data in ``experiments/data/`` (copies of ``docs/results/``, which the benches write), so an
installed vlasteer reads them without a source checkout.
"""

from __future__ import annotations

import json
from importlib import resources

from vlasteer.phases.rundir import RunDir
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table

BENCH_RESULTS = resources.files("vlasteer.phases.experiments") / "data"
"""Shipped benchmark results E8 imports: ``search_efficiency.json``, ``search_efficiency_tabletop.json``."""


def experiment_e8(run: RunDir) -> Experiment:
    path = run.path("search", "results.json")
    rows, series = [], {}
    if path.is_file():
        res = json.loads(path.read_text())
        for s in res["searches"]:
            rows.append(
                (
                    f"{s['task']} @ {s['context']}",
                    res["method"],
                    s["spent"],
                    s["base"]["pulls"],
                    s["best"],
                    Cell(s["delta_hat"], s["delta_se"], 0),
                )
            )
        series["run_searches"] = res["searches"]
    tables = [
        Table(
            "This run's searches",
            ("(task, context)", "method", "candidate rollouts", "base rollouts", "ℓ*", "Δ̂(ℓ*)"),
            tuple(rows),
        )
    ]
    notes = [
        "This run's searches use one method; compare methods with `vlasteer search --search.arm.method lucb`."
    ]
    bench = BENCH_RESULTS / "search_efficiency.json"
    if bench.is_file():
        data = json.loads(bench.read_text())
        tables.append(
            Table(
                "Synthetic bandits (bench/search_efficiency.py): rollouts spent vs P(best chosen)",
                ("scenario / method", "rollouts", "P(best)", "P(within 0.05)", "regret"),
                tuple(
                    (
                        f"{r['scenario']} / {r['method']}",
                        Cell(r["spent"], r.get("spent_se", 0.0), 0),
                        Cell(r["hit"], r.get("hit_se", 0.0), 0),
                        Cell(r["good"], r.get("good_se", 0.0), 0),
                        Cell(r["regret"], r.get("regret_se", 0.0), 0),
                    )
                    for r in data["rows"]
                ),
                percent=False,
            )
        )
        series["synthetic"] = data["rows"]
        notes.append(
            f"The method comparison is imported from {bench.name} ({data.get('note', '')}), not measured on this run's tabletop."
        )
    tabletop = BENCH_RESULTS / "search_efficiency_tabletop.json"
    if tabletop.is_file():
        data = json.loads(tabletop.read_text())
        pooled = [r for r in data["rows"] if r["problem"] == "all"]
        tables.append(
            Table(
                "Tabletop searches (bench/search_efficiency_tabletop.py), pooled over its problems: "
                "rollouts spent vs P(chosen within 0.05 of the true best)",
                ("method", "rollouts", "rounds", "P(within 0.05)", "regret", "winner's-curse bias of Δ̂"),
                tuple(
                    (
                        r["method"],
                        Cell(r["spent"], r.get("spent_se", 0.0), 0),
                        Cell(r["rounds"], r.get("rounds_se", 0.0), 0),
                        Cell(r["good"], r.get("good_se", 0.0), 0),
                        Cell(r["regret"], r.get("regret_se", 0.0), 0),
                        Cell(r["bias"], r.get("bias_se", 0.0), 0),
                    )
                    for r in pooled
                ),
                percent=False,
            )
        )
        series["tabletop"] = pooled
        met = {m: v["met"] for m, v in data.get("verdicts", {}).items()}
        notes.append(
            f"The tabletop comparison is imported from {tabletop.name} ({len(data['problems'])} (task, context) "
            "problems, truth from separate rollouts; docs/calibration.md), measured with the shipped VLA, not "
            f"this run's. Target (adaptive as good with at most half of SH's rollouts) met by: "
            f"{', '.join(m for m, ok in met.items() if ok) or 'none'}."
        )
    return Experiment(
        "E8",
        "Search efficiency: successive halving against an adaptive method",
        tables=tuple(tables),
        series=series,
        notes=tuple(notes),
    )
