"""Pair two arms' episodes on their shared seeds, combination by combination, for the claims' intervals.

Input is the ``Episodes`` records an experiment stored (``vlasteer.results``); output is, per
(condition, perturbation, task[, size]), the two arms' outcomes aligned on the seeds both finished,
which is what ``vlasteer.stats.paired.pooled_difference`` takes. An episode that errored under one arm
drops out of that seed's pair.
"""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from vlasteer.results import Episodes

Cells = dict[tuple, tuple[np.ndarray, np.ndarray]]
"""combination -> (a, b): outcomes of the two arms on the combination's shared seeds, in seed order."""


@dataclass(frozen=True)
class Arm:
    """Which records make up one side of a comparison: an arm name, and for E3 a fine-tuning size."""

    name: str
    size: int = 0

    def picks(self, r: Episodes) -> bool:
        return r.arm == self.name and r.size == self.size


def success(r: Episodes, i: int) -> float:
    return float(r.success[i])


def paired_cells(
    records: Iterable[Episodes],
    a: Arm,
    b: Arm,
    where: Callable[[Episodes], bool] = lambda r: True,
    value: Callable[[Episodes, int], float] = success,
    keep: Callable[[Episodes, int, Episodes, int], bool] = lambda ra, i, rb, j: True,
) -> Cells:
    """Per combination that ``where`` accepts and both arms ran: their ``value`` on the shared seeds.

    ``keep(ra, i, rb, j)`` can drop pairs (e.g. keep only seeds where both succeeded, for lengths).
    """
    by_combo: dict[tuple, dict[str, Episodes]] = {}
    for r in records:
        if not where(r):
            continue
        for side, arm in (("a", a), ("b", b)):
            if arm.picks(r):
                by_combo.setdefault(r.combo, {})[side] = r
    out: Cells = {}
    for combo, sides in by_combo.items():
        if set(sides) != {"a", "b"}:
            continue
        ra, rb = sides["a"], sides["b"]
        index_b = {s: j for j, s in enumerate(rb.seeds)}
        xs, ys = [], []
        for i, s in enumerate(ra.seeds):
            j = index_b.get(s)
            if j is not None and keep(ra, i, rb, j):
                xs.append(value(ra, i))
                ys.append(value(rb, j))
        if xs:
            out[combo] = (np.array(xs), np.array(ys))
    return out


def n_pairs(cells: Cells) -> int:
    return sum(len(a) for a, _ in cells.values())


def means(cells: Cells) -> tuple[float, float]:
    """The two arms' pooled means over the paired episodes."""
    a = np.concatenate([x for x, _ in cells.values()])
    b = np.concatenate([y for _, y in cells.values()])
    return float(a.mean()), float(b.mean())
