"""Pieces the experiments share: the evaluation combinations, pooled success cells and per-seed records."""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

from vlasteer.phases.rundir import RunDir
from vlasteer.results import Cell
from vlasteer.results import Episodes

Combo = tuple[str, str, str]
"""(condition, perturbation, task)."""
Results = Mapping[tuple[str, str, str, str], Sequence[Any]]
"""(method, condition, perturbation, task) -> ``EpisodeResult``s on the combination's shared seeds."""


def combos(run: RunDir) -> tuple[list[Combo], list[Combo]]:
    """The main combinations (conditions × perturbations × training tasks) and the Compose ones."""
    e = run.config.evaluate
    main = list(itertools.product(e.conditions, e.perturbations, run.config.exp.tasks))
    compose = [(e.compose_condition, "nominal", t) for t in e.compose_tasks]
    return main, compose


def cell(results: Sequence[Any]) -> Cell:
    """Success rate ± binomial s.e. over the episodes that ran (errored ones are left out)."""
    ok = [r for r in results if r.ok]
    return Cell.success_rate(sum(r.success for r in ok), len(ok))


def pool(res: Results, method: str, **where: str) -> list[Any]:
    """Every result of ``method`` in the combinations matching ``where`` (condition=, perturbation=, task=)."""
    keys = ("condition", "perturbation", "task")
    out = []
    for (m, *combo), rs in res.items():
        if m == method and all(combo[keys.index(k)] == v for k, v in where.items()):
            out.extend(rs)
    return out


def scene(run: RunDir, condition: str) -> str:
    """A condition's row label: ID or OOD relative to the LFP's training scene, as in the paper."""
    return f"{condition} (ID)" if condition == run.config.exp.condition else f"{condition} (OOD)"


def episode_records(res: Results, reused: Mapping[tuple[str, ...], int] | None = None) -> list[Episodes]:
    """One ``Episodes`` record per (method, combination) of ``res``; ``reused`` counts gate-refused reuses."""
    reused = reused or {}
    return [Episodes.of(key[0], rs, reused=reused.get(key, 0)) for key, rs in res.items() if rs]
