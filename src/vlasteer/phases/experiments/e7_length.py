"""E7: mean length of successful trajectories per method and condition (control steps)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from vlasteer.methods import label
from vlasteer.phases.experiments.common import Results
from vlasteer.phases.experiments.common import pool
from vlasteer.phases.experiments.common import scene
from vlasteer.phases.rundir import RunDir
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table


def length(results: Sequence[Any]) -> Cell:
    """Mean length of the successful episodes ± the standard error of the mean (NaN when none succeeded)."""
    lens = [r.length for r in results if r.ok and r.success]
    if not lens:
        return Cell(math.nan, 0.0, 0)
    se = float(np.std(lens, ddof=1) / math.sqrt(len(lens))) if len(lens) > 1 else 0.0
    return Cell(float(np.mean(lens)), se, len(lens))


def experiment_e7(run: RunDir, res: Results, methods: Sequence[str]) -> Experiment:
    """E7 from the training-task results ``res``. The per-seed lengths for paired comparisons are E1's
    ``episodes`` records (the same episodes)."""
    e = run.config.evaluate
    rows = tuple(
        (scene(run, cond), *[length(pool(res, m, condition=cond)) for m in methods]) for cond in e.conditions
    )
    rows += (
        (
            "all",
            *[length([r for cond in e.conditions for r in pool(res, m, condition=cond)]) for m in methods],
        ),
    )
    return Experiment(
        "E7",
        "Mean length of successful trajectories (control steps)",
        tables=(
            Table(
                "Mean successful episode length (steps)",
                ("condition", *[label(m) for m in methods]),
                rows,
                percent=False,
            ),
        ),
        series={
            "lengths": [
                {
                    "method": m,
                    "condition": cond,
                    "lengths": [int(r.length) for r in pool(res, m, condition=cond) if r.ok and r.success],
                }
                for m in methods
                for cond in e.conditions
            ]
        },
        notes=("Only successful episodes count; ± is the standard error of the mean.",),
    )
