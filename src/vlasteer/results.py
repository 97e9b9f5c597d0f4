"""Experiment results as data: what `evaluate` and the other stages write, and what `report` reads.

Every experiment (E1 ... E8 in DESIGN.md) is stored as one JSON file ``<run>/metrics/<id>.json`` holding an
``Experiment``: tables of cells (a mean with its standard error and sample size) plus the raw series its plots
need. The report is rebuilt from these files alone, so ``vlasteer report --run DIR`` never reruns anything.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any

from vlasteer.config import write_json


@dataclass(frozen=True)
class Cell:
    """One measured number: a mean, its standard error and how many samples it pools."""

    mean: float
    se: float = 0.0
    n: int = 0

    @staticmethod
    def success_rate(successes: int, n: int) -> Cell:
        """Binomial success rate with the standard error sqrt(p(1-p)/n)."""
        if n <= 0:
            return Cell(math.nan, math.nan, 0)
        p = successes / n
        return Cell(p, math.sqrt(p * (1 - p) / n), n)

    def format(self, percent: bool = True, digits: int = 1) -> str:
        if self.mean is None or (isinstance(self.mean, float) and math.isnan(self.mean)):
            return "n/a"
        scale = 100.0 if percent else 1.0
        text = f"{self.mean * scale:.{digits}f}"
        if self.se:
            text += f" ± {self.se * scale:.{digits}f}"
        return text


@dataclass(frozen=True)
class Table:
    """A table laid out like the paper's: one row per condition/task/method, cells are numbers or text."""

    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]
    """Each row: a label then one entry per remaining column (a ``Cell``, a number or a string)."""
    percent: bool = True
    """Cells are rates shown as percentages."""
    caption: str = ""


@dataclass(frozen=True)
class Experiment:
    id: str
    """"E1" ... "E8"."""
    title: str
    tables: tuple[Table, ...] = ()
    series: dict[str, Any] = field(default_factory=dict)
    """Raw numbers the plots need (e.g. the alpha sweep), keyed by name."""
    notes: tuple[str, ...] = ()
    """Plain-language remarks: what was measured, how, and anything that limits it."""

    def save(self, run_dir: str | Path) -> Path:
        return write_json(Path(run_dir) / "metrics" / f"{self.id}.json", self)

    @staticmethod
    def load(path: str | Path) -> Experiment:
        data = json.loads(Path(path).read_text())
        tables = tuple(
            Table(
                title=t["title"],
                columns=tuple(t["columns"]),
                rows=tuple(tuple(_cell(v) for v in row) for row in t["rows"]),
                percent=t.get("percent", True),
                caption=t.get("caption", ""),
            )
            for t in data.get("tables", [])
        )
        return Experiment(
            data["id"], data["title"], tables, data.get("series", {}), tuple(data.get("notes", []))
        )


def load_experiments(run_dir: str | Path, ids: Sequence[str] | None = None) -> dict[str, Experiment]:
    """All experiments stored under ``<run>/metrics`` (or the given ids), by id."""
    found = {p.stem: Experiment.load(p) for p in sorted((Path(run_dir) / "metrics").glob("E*.json"))}
    return {k: v for k, v in found.items() if ids is None or k in ids}


def _cell(value: Any) -> Any:
    if isinstance(value, dict) and set(value) >= {"mean", "se"}:
        mean = value["mean"]
        return Cell(
            math.nan if mean is None else float(mean), float(value["se"] or 0.0), int(value.get("n", 0))
        )
    return value
