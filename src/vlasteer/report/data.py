"""The views the report's plots and claims need, read from the series that evaluate writes, by name.

Each function reads the documented ``series`` keys of one experiment (docs/report.md): method names
and labels are looked up in ``vlasteer.methods`` exactly, E5 variants by their names, and nothing is
parsed back from a table's display labels. Success grids come from the typed ``Episodes`` records.
An experiment without a series gives an empty view (the report says "not measured"); a series that
names a method vlasteer does not know is a ``ResultsError`` naming it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from vlasteer.methods import METHODS
from vlasteer.methods import label
from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import ResultsError
from vlasteer.results import episodes

VARIANTS = ("open_loop", "phrase", "trajectory")
"""E5's search variants, by the names evaluate writes."""
LABELS = set(METHODS.values())


def _label(method: str) -> str:
    try:
        return label(method)
    except KeyError as err:
        raise ResultsError(f"a record names {err.args[0]}") from None


def _known_label(name: str, where: str) -> str:
    if name not in LABELS:
        raise ResultsError(
            f"{where}: unknown method label {name!r}; labels are {', '.join(METHODS.values())}"
        )
    return name


def as_cell(value: Any) -> Cell | None:
    """A ``Cell`` from a Cell or its stored {mean, se, n} dict; None for anything else or a NaN mean."""
    if isinstance(value, Mapping) and "mean" in value:
        if value["mean"] is None:
            return None
        value = Cell(float(value["mean"]), float(value.get("se") or 0.0), int(value.get("n") or 0))
    if not isinstance(value, Cell) or not math.isfinite(value.mean):
        return None
    return value


@dataclass(frozen=True)
class Grid:
    """Cells indexed two ways, e.g. method label -> condition -> Cell, in the order they were written."""

    cells: dict[str, dict[str, Cell]]

    def get(self, outer: str, inner: str) -> Cell | None:
        return self.cells.get(outer, {}).get(inner)

    @property
    def outer(self) -> list[str]:
        return list(self.cells)

    @property
    def inner(self) -> list[str]:
        seen: dict[str, None] = {}
        for row in self.cells.values():
            seen.update(dict.fromkeys(row))
        return list(seen)

    def __bool__(self) -> bool:
        return any(self.cells.values())


# -- E1 / E2 / E7 ----------------------------------------------------------------------------------------


def success_grid(exp: Experiment | None) -> Grid:
    """E1: method label -> condition -> success Cell; E2: method label -> task -> Cell (from the records)."""
    if exp is None:
        return Grid({})
    by = "task" if exp.id == "E2" else "condition"
    counts: dict[str, dict[str, list[int]]] = {}
    for r in episodes(exp):
        tally = counts.setdefault(_label(r.arm), {}).setdefault(getattr(r, by), [0, 0])
        tally[0] += sum(r.success)
        tally[1] += len(r.seeds)
    return Grid(
        {m: {g: Cell.success_rate(k, n) for g, (k, n) in groups.items() if n} for m, groups in counts.items()}
    )


def length_grid(exp: Experiment | None) -> Grid:
    """E7: method label -> condition -> mean successful length Cell, from the ``lengths`` records."""
    pooled: dict[str, dict[str, list[float]]] = {}
    for r in exp.series.get("lengths", []) if exp is not None else []:
        pooled.setdefault(_label(r["method"]), {}).setdefault(str(r["condition"]), []).extend(
            float(x) for x in r["lengths"]
        )
    cells: dict[str, dict[str, Cell]] = {}
    for m, groups in pooled.items():
        for g, xs in groups.items():
            if xs:
                mean = sum(xs) / len(xs)
                sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
                cells.setdefault(m, {})[g] = Cell(mean, sd / math.sqrt(len(xs)), len(xs))
    return Grid(cells)


def id_conditions(exp: Experiment | None, conditions: Sequence[str]) -> list[str]:
    """The conditions in distribution for the LFP (series ``id_conditions``); the rest are OOD."""
    named = set(exp.series.get("id_conditions", [])) if exp is not None else set()
    return [c for c in conditions if c in named]


# -- E3 ---------------------------------------------------------------------------------------------------


def scaling(exp: Experiment | None) -> dict[str, dict[str, dict[int, Cell]]]:
    """E3: method label -> setting (nominal / visual / semantic) -> rollouts -> success Cell."""
    out: dict[str, dict[str, dict[int, Cell]]] = {}
    for method, settings in (exp.series.get("scaling", {}) if exp is not None else {}).items():
        name = _known_label(method, "E3 scaling")
        for setting, points in settings.items():
            for p in points:
                if (c := as_cell(p)) is not None:
                    out.setdefault(name, {}).setdefault(str(setting), {})[int(p["rollouts"])] = c
    return out


# -- E4 ---------------------------------------------------------------------------------------------------


def confusion_rates(value: Mapping[str, Any]) -> dict[str, float]:
    """Rates of a stored confusion entry (``vlasteer.calibration.Confusion.to_dict``)."""
    keys = ("accuracy", "tpr", "fpr", "tnr", "fnr", "refusal_rate", "n_harmful", "n")
    return {k: float(value[k]) if value[k] is not None else math.nan for k in keys if k in value}


def confusion(exp: Experiment | None) -> dict[str, dict[str, float]]:
    """E4: gate label (NR, RFT, CP) -> rate name -> value in [0, 1]."""
    series = exp.series.get("confusion", {}) if exp is not None else {}
    return {_known_label(k, "E4 confusion"): confusion_rates(v) for k, v in series.items()}


def refusal_success(exp: Experiment | None) -> dict[str, Cell]:
    """E4: success of NR, RFT and CP over the evaluation episodes (from the records)."""
    counts: dict[str, list[int]] = {}
    for r in episodes(exp):
        if r.arm in ("nr", "rft", "cp"):
            tally = counts.setdefault(_label(r.arm), [0, 0])
            tally[0] += sum(r.success)
            tally[1] += len(r.seeds)
    return {m: Cell.success_rate(k, n) for m, (k, n) in counts.items() if n}


def refusal_fpr(exp: Experiment | None) -> dict[str, float]:
    """E4: FPR of each gate on the evaluation episodes (series ``fpr``); NR steers always."""
    series = exp.series.get("fpr", {}) if exp is not None else {}
    return {
        _known_label(k, "E4 fpr"): float(v)
        for k, v in series.items()
        if isinstance(v, (int, float)) and math.isfinite(v)
    }


@dataclass(frozen=True)
class SweepPoint:
    alpha: float
    fpr_mean: float
    fpr_sd: float
    """Standard deviation over splits (the paper's band)."""
    fpr_se: float
    n_splits: int
    fpr_margin: float = math.nan
    """One-sided binomial margin of the FPR over harmful combinations (grouped sweep); NaN if not stored."""


def _num(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) else math.nan


def alpha_sweep(exp: Experiment | None) -> list[SweepPoint]:
    """E4: target α against empirical FPR over combination-wise splits (rows of
    ``vlasteer.stats.calibration.GroupedSweepRow``), sorted by α."""
    points = []
    for r in exp.series.get("alpha_sweep", []) if exp is not None else []:
        k = int(r.get("n_splits") or 0)
        sd = _num(r.get("fpr_sd"))
        se = sd / math.sqrt(k) if k > 0 and math.isfinite(sd) else math.nan
        points.append(
            SweepPoint(float(r["alpha"]), _num(r.get("fpr_mean")), sd, se, k, _num(r.get("fpr_margin")))
        )
    return sorted(points, key=lambda p: p.alpha)


def target_alpha(exp: Experiment | None) -> float:
    value = exp.series.get("alpha") if exp is not None else None
    return float(value) if isinstance(value, (int, float)) else 0.1


@dataclass(frozen=True)
class CurvePoint:
    label: str
    """"α=0.10" for a calibrated threshold, or the method ("NR", "VLA")."""
    alpha: float | None
    fpr: float
    success: float
    n: int


def refusal_curve(exp: Experiment | None) -> list[CurvePoint]:
    """E4: success against FPR as the threshold moves (series ``success_vs_fpr``), in α order."""
    out = []
    for r in exp.series.get("success_vs_fpr", []) if exp is not None else []:
        fpr, success = _num(r.get("fpr")), _num(r.get("success"))
        if not (math.isfinite(fpr) and math.isfinite(success)):
            continue
        alpha = r.get("alpha")
        name = str(r.get("label") or f"α={float(alpha):.2f}")
        out.append(
            CurvePoint(name, None if alpha is None else float(alpha), fpr, success, int(r.get("n") or 0))
        )
    return sorted(out, key=lambda p: (p.alpha is None, p.alpha or 0.0))


# -- E5 ---------------------------------------------------------------------------------------------------


def _variant_cells(series: Any, where: str) -> dict[str, Cell]:
    out = {}
    for k, v in (series or {}).items():
        if k not in VARIANTS:
            raise ResultsError(f"{where}: unknown search variant {k!r}; variants are {', '.join(VARIANTS)}")
        if (c := as_cell(v)) is not None:
            out[k] = c
    return out


def ablation_kind(exp: Experiment | None) -> str:
    """E5's numbers: "distilled" (each variant's calibrated policy, closed loop: the paper's table),
    "replay" (each variant's ℓ* replayed open-loop), or "" when neither is there."""
    if exp is None:
        return ""
    if _variant_cells(exp.series.get("distilled", {}).get("success"), "E5 distilled"):
        return "distilled"
    return "replay" if _variant_cells(exp.series.get("success"), "E5") else ""


def ablation(exp: Experiment | None) -> dict[str, Cell]:
    """E5: variant -> success Cell; the distilled numbers when present."""
    if exp is None:
        return {}
    distilled = _variant_cells(exp.series.get("distilled", {}).get("success"), "E5 distilled")
    return distilled or _variant_cells(exp.series.get("success"), "E5")


def ablation_refusal(exp: Experiment | None) -> dict[str, Cell]:
    """E5 distilled: variant -> fraction of episodes its gate refused ({} without the distilled run)."""
    if exp is None:
        return {}
    return _variant_cells(exp.series.get("distilled", {}).get("refusal"), "E5 distilled refusal")


# -- E6 ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LatencyRow:
    config: str
    vla_ms: Cell | None
    lfp_ms: Cell | None
    total_ms: Cell | None
    replan_hz: float | None


def latency(exp: Experiment | None) -> list[LatencyRow]:
    """E6: one row per (configuration, regime), from the series ``latency``."""
    out = []
    for r in exp.series.get("latency", []) if exp is not None else []:

        def cell(key: str, r: Mapping = r) -> Cell | None:
            v = r.get(key)
            if not isinstance(v, (int, float)):
                return None
            return Cell(float(v), float(r.get(f"{key}_se") or 0.0), int(r.get("n") or 0))

        name = str(r["config"])
        mode = r.get("regime") or r.get("mode")
        if mode and str(mode) not in name:
            name += f" ({mode})"
        total, hz = cell("total_ms"), r.get("replan_hz")
        if hz is None and total is not None and total.mean > 0:
            hz = 1000.0 / total.mean
        out.append(LatencyRow(name, cell("vla_ms"), cell("lfp_ms"), total, None if hz is None else float(hz)))
    return out


# -- E8 ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EfficiencyPoint:
    method: str
    scenario: str
    spent: float
    spent_se: float
    p_best: float
    p_best_se: float


def efficiency(exp: Experiment | None) -> list[EfficiencyPoint]:
    """E8: rollouts spent against P(the best candidate is chosen), per method and scenario (``synthetic``)."""
    return [
        EfficiencyPoint(
            str(r["method"]),
            str(r.get("scenario", "")),
            float(r["spent"]),
            _num(r.get("spent_se", 0.0)),
            float(r["hit"]),
            _num(r.get("hit_se", 0.0)),
        )
        for r in (exp.series.get("synthetic", []) if exp is not None else [])
    ]
