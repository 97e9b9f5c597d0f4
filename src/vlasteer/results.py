"""Experiment results as data: what `evaluate` and the other stages write, and what `report` reads.

Every experiment (E1 ... E8 in DESIGN.md) is stored as one JSON file ``<run>/metrics/<id>.json`` holding an
``Experiment``: tables of cells (a mean with its standard error and sample size) plus the raw series its plots
need. The report is rebuilt from these files alone, so ``vlasteer report --run DIR`` never reruns anything.

Claims compare methods episode by episode, so every experiment that runs methods on shared seeds also
stores ``series["episodes"]``: a list of ``Episodes`` records, one per (arm, condition, perturbation,
task[, size]), with each finished episode's seed, success and length. Two arms are paired on the seeds
they share. Files carry ``version`` (``SCHEMA_VERSION``); reading a file or record with a field this
version does not know, or without one it needs, is a ``ResultsError`` naming the fields.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from pathlib import Path
from typing import Any

from vlasteer.config import write_json
from vlasteer.errors import VlasteerError

SCHEMA_VERSION = 2
"""Version of the files under ``RUN/metrics``: 2 added ``version`` and the ``Episodes`` records."""


class ResultsError(VlasteerError, ValueError):
    """A stored result does not match the schema (a field unknown, missing or of the wrong version)."""


def check_fields(kind: str, data: Any, required: Sequence[str], optional: Sequence[str] = ()) -> None:
    """``data`` is a dict with every field of ``required`` and no field outside ``required`` + ``optional``."""
    if not isinstance(data, dict):
        raise ResultsError(f"{kind}: expected a JSON object, got {type(data).__name__}")
    missing = [k for k in required if k not in data]
    unknown = sorted(set(data) - set(required) - set(optional))
    if missing or unknown:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + (
            [f"unknown {', '.join(unknown)}"] if unknown else []
        )
        raise ResultsError(
            f"{kind}: {'; '.join(parts)} (schema version {SCHEMA_VERSION}; rerun `vlasteer evaluate` to "
            "rewrite the run's metrics with this version)"
        )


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
class Episodes:
    """The finished episodes one arm ran in one combination, in seed order (errored episodes left out).

    ``arm`` is a method name (``vlasteer.methods.METHODS``) or an E5 search variant. Arms of one
    experiment run the same specs, so two arms are compared on the seeds both finished.
    """

    arm: str
    condition: str
    perturbation: str
    task: str
    seeds: tuple[int, ...]
    success: tuple[bool, ...]
    length: tuple[int, ...]
    """Control steps of each episode (wait steps excluded)."""
    errors: int = 0
    """Episodes of the combination that ended in an infrastructure error (not in ``seeds``)."""
    reused: int = 0
    """Episodes taken from the VLA's episode of the same seed because the gate refused (not rerun)."""
    size: int = 0
    """E3 only: successful rollouts per (task, context) the arm was fine-tuned on (0 elsewhere)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        object.__setattr__(self, "success", tuple(bool(s) for s in self.success))
        object.__setattr__(self, "length", tuple(int(x) for x in self.length))
        if not len(self.seeds) == len(self.success) == len(self.length):
            raise ResultsError(
                f"Episodes {self.arm}/{self.condition}/{self.perturbation}/{self.task}: seeds, success and "
                f"length differ in length ({len(self.seeds)}, {len(self.success)}, {len(self.length)})"
            )
        if len(set(self.seeds)) != len(self.seeds):
            raise ResultsError(f"Episodes {self.arm}/{self.condition}/{self.task}: repeated seeds")

    @property
    def combo(self) -> tuple[str, str, str]:
        return (self.condition, self.perturbation, self.task)

    @staticmethod
    def of(arm: str, results: Sequence[Any], reused: int = 0, size: int = 0) -> Episodes:
        """The record of ``results`` (``EpisodeResult``s of one combination, all with the same spec fields)."""
        if not results:
            raise ResultsError(f"Episodes.of({arm!r}): no results")
        spec = results[0].spec
        ok = sorted((r for r in results if r.ok), key=lambda r: r.spec.seed)
        return Episodes(
            arm,
            spec.condition,
            spec.perturbation,
            spec.task,
            tuple(r.spec.seed for r in ok),
            tuple(bool(r.success) for r in ok),
            tuple(int(r.length) for r in ok),
            errors=sum(not r.ok for r in results),
            reused=reused,
            size=size,
        )

    @staticmethod
    def from_dict(data: Any) -> Episodes:
        names = [f.name for f in dataclasses.fields(Episodes)]
        check_fields("Episodes record", data, names[:7], names[7:])
        return Episodes(**data)


def episodes(exp: Experiment | None, key: str = "episodes") -> list[Episodes]:
    """The ``Episodes`` records in ``exp.series[key]`` (empty when none); a malformed one is a ``ResultsError``."""
    if exp is None:
        return []
    rows = exp.series.get(key, [])
    return [r if isinstance(r, Episodes) else Episodes.from_dict(r) for r in rows]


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
    version: int = SCHEMA_VERSION

    def save(self, run_dir: str | Path) -> Path:
        return write_json(Path(run_dir) / "metrics" / f"{self.id}.json", self)

    @staticmethod
    def load(path: str | Path) -> Experiment:
        data = json.loads(Path(path).read_text())
        check_fields(f"{Path(path).name}", data, ("id", "title", "version"), ("tables", "series", "notes"))
        if data["version"] != SCHEMA_VERSION:
            raise ResultsError(
                f"{Path(path).name}: schema version {data['version']}, this vlasteer reads version "
                f"{SCHEMA_VERSION}; rerun `vlasteer evaluate` to rewrite the run's metrics"
            )
        for t in data.get("tables", []):
            check_fields(f"{Path(path).name} table", t, ("title", "columns", "rows"), ("percent", "caption"))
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
        series = data.get("series", {})
        if "episodes" in series:  # typed: a malformed record fails here, naming its fields
            series = {**series, "episodes": [Episodes.from_dict(r) for r in series["episodes"]]}
        return Experiment(data["id"], data["title"], tables, series, tuple(data.get("notes", [])))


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
