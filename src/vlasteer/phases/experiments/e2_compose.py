"""E2: novel task composition, every Compose method per Compose task (paired seeds)."""

from __future__ import annotations

from collections.abc import Sequence

from vlasteer.methods import label
from vlasteer.phases.experiments.common import Results
from vlasteer.phases.experiments.common import cell
from vlasteer.phases.experiments.common import episode_records
from vlasteer.phases.rundir import RunDir
from vlasteer.results import Experiment
from vlasteer.results import Table


def experiment_e2(run: RunDir, res: Results, methods: Sequence[str]) -> Experiment:
    """E2 from ``res`` (it reads only the Compose combinations); ``methods``: the Compose methods built."""
    e = run.config.evaluate

    def results(m: str, t: str) -> Sequence:
        return res.get((m, e.compose_condition, "nominal", t), [])

    rows = tuple((t, *[cell(results(m, t)) for m in methods]) for t in e.compose_tasks)
    pooled = ("all", *[cell([r for t in e.compose_tasks for r in results(m, t)]) for m in methods])
    mine = {(m, e.compose_condition, "nominal", t): results(m, t) for m in methods for t in e.compose_tasks}
    return Experiment(
        "E2",
        "Novel task composition",
        tables=(
            Table(
                f"Compose tasks in {e.compose_condition!r}, nominal instruction",
                ("task", *[label(m) for m in methods]),
                (*rows, pooled),
            ),
        ),
        series={
            "success": [
                {
                    "method": m,
                    "task": t,
                    "successes": int(sum(r.success for r in results(m, t) if r.ok)),
                    "n": int(sum(r.ok for r in results(m, t))),
                }
                for m in methods
                for t in e.compose_tasks
            ],
            "episodes": episode_records(mine),
        },
        notes=(
            f"{e.compose_rollouts} rollouts per (method, task); the LFP never saw these tasks.",
            *([run.benchmark.compose_note] if run.benchmark.compose_note else []),
        ),
    )
