"""Read the numbers the report needs out of stored experiments, whatever shape they were written in.

The stages write each experiment as a ``vlasteer.results.Experiment``: tables laid out for people and
``series`` for plots. This module turns one into the few views the plots and the claims use (for
example E1 as method -> condition -> ``Cell``). It prefers the ``series`` keys documented in
``docs/report.md`` and falls back to reading the experiment's tables by their row and column labels,
so a stage that only wrote tables still gets plots and claim verdicts. Every function returns an empty
view (never raises) when the numbers are not there; callers say "not measured".
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from collections.abc import Mapping
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from vlasteer.results import Cell
from vlasteer.results import Experiment
from vlasteer.results import Table

# Canonical method names, each with the spellings stages and papers use (compared after ``norm``).
METHODS: dict[str, tuple[str, ...]] = {
    "VLA": ("vla", "pivla", "base vla", "task instruction"),
    "VLA-SFT": ("vla-sft", "vlasft", "vla sft", "vla_sft"),
    "Base": ("base", "pibase", "base lfp", "basevlm", "zero-shot"),
    "SFT": ("sft", "pisft", "sftpolicy"),
    "RFT": ("rft", "pirft", "langpolicy", "threshold 0"),
    "CP": ("cp", "picp", "langpolicycal", "conformal", "rft+cp", "rft-cp"),
    "NR": ("nr", "pinr", "no refusal", "never refuse", "langpolicynr"),
}

# E5 ablation variants.
SEARCH_VARIANTS: dict[str, tuple[str, ...]] = {
    "open_loop": (
        "open_loop",
        "ol",
        "open-loop",
        "open loop",
        "static",
        "static rewrite",
        "ol static rewrite",
    ),
    "phrase": ("phrase", "phrase-level", "phrase (cl)", "phrase cl", "phrase level"),
    "trajectory": ("trajectory", "traj", "traj. (cl)", "trajectory-level", "traj cl", "trajectory (cl)"),
}

LFP_TRAIN_CONDITION = "viewpoint"
"""The LFP's training scene on the tabletop: ID for the LFP, as Visual-Viewpoint in the paper."""


def norm(text: Any) -> str:
    """Lower-case alphanumerics only, so "π^VLA-SFT", "vla_sft" and "VLA SFT" compare equal."""
    text = str(text).lower().replace("π", "pi").replace("\\pi", "pi")
    return re.sub(r"[^a-z0-9]", "", text)


def match(label: Any, names: Mapping[str, Sequence[str]]) -> str | None:
    """The canonical name ``label`` spells: an exact alias, else the longest alias it starts with."""
    key = norm(label)
    if not key:
        return None
    # "π^VLA-SFT" -> "pivlasft": also try it without the policy symbol.
    keys = (key, key[2:]) if key.startswith("pi") and len(key) > 2 else (key,)
    best, best_len = None, 0
    for name, aliases in names.items():
        for alias in (name, *aliases):
            a = norm(alias)
            if not a:
                continue
            if a in keys:
                return name
            if any(k.startswith(a) for k in keys) and len(a) > best_len:
                best, best_len = name, len(a)
    return best


def as_cell(value: Any) -> Cell | None:
    """A ``Cell`` from a Cell, a {mean, se, n} dict or a bare number; None for anything else or NaN."""
    if isinstance(value, Cell):
        cell = value
    elif isinstance(value, Mapping) and "mean" in value:
        mean = value.get("mean")
        if mean is None:
            return None
        se = value.get("se", value.get("sem", 0.0)) or 0.0
        cell = Cell(float(mean), float(se), int(value.get("n", 0) or 0))
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        cell = Cell(float(value))
    else:
        return None
    return None if not math.isfinite(cell.mean) else cell


def pool(cells: Iterable[Cell]) -> Cell | None:
    """Pool cells over disjoint episode sets: n-weighted mean, se = sqrt(sum (n_i se_i)^2) / N.

    With unknown sample sizes (n = 0) the cells count equally.
    """
    cells = [c for c in cells if c is not None]
    if not cells:
        return None
    if all(c.n > 0 for c in cells):
        total = sum(c.n for c in cells)
        mean = sum(c.mean * c.n for c in cells) / total
        se = math.sqrt(sum((c.n * c.se) ** 2 for c in cells)) / total
        return Cell(mean, se, total)
    k = len(cells)
    return Cell(sum(c.mean for c in cells) / k, math.sqrt(sum(c.se**2 for c in cells)) / k, 0)


@dataclass(frozen=True)
class Grid:
    """Cells indexed two ways, e.g. method -> condition -> Cell, with the order they were written in."""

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


def _grid_from_series(value: Any, outer_names: Mapping[str, Sequence[str]] | None = None) -> Grid:
    cells: dict[str, dict[str, Cell]] = {}
    if not isinstance(value, Mapping):
        return Grid({})
    for outer, row in value.items():
        if not isinstance(row, Mapping):
            continue
        name = (match(outer, outer_names) if outer_names else None) or str(outer)
        parsed = {str(k): c for k, v in row.items() if (c := as_cell(v)) is not None}
        if parsed:
            cells[name] = parsed
    return Grid(cells)


POOLED_LABELS = ("all", "pooled", "total", "overall", "mean")


def is_pooled(label: Any) -> bool:
    """A table's summary row ("all", "pooled"): left out when cells are pooled again."""
    return norm(label) in POOLED_LABELS


def grid_from_tables(tables: Sequence[Table], names: Mapping[str, Sequence[str]]) -> Grid:
    """Read ``name -> other label -> Cell`` from the first table whose rows or columns are ``names``.

    The paper lays E1 out with methods as columns and E2 with methods as rows; both are read.
    """
    for table in tables:
        headers = list(table.columns)
        col_names = [match(h, names) for h in headers[1:]]
        if sum(n is not None for n in col_names) >= 2 or (
            col_names and all(n is not None for n in col_names)
        ):
            cells: dict[str, dict[str, Cell]] = {}
            for row in table.rows:
                label = str(row[0])
                if is_pooled(label):
                    continue
                for name, value in zip(col_names, row[1:], strict=False):
                    if name is not None and (c := as_cell(value)) is not None:
                        cells.setdefault(name, {})[label] = c
            if cells:
                return Grid(cells)
        cells = {}
        for row in table.rows:
            name = match(row[0], names)
            if name is None:
                continue
            for header, value in zip(headers[1:], row[1:], strict=False):
                if is_pooled(header):
                    continue
                if (c := as_cell(value)) is not None:
                    cells.setdefault(name, {})[str(header)] = c
        if cells:
            return Grid(cells)
    return Grid({})


def _records(value: Any) -> list[Mapping[str, Any]]:
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [r for r in value if isinstance(r, Mapping) and "method" in r]
    return []


def _by_key(records: Sequence[Mapping[str, Any]], by: str | None) -> str | None:
    """The record field to group by: ``by`` if given, else condition, else task."""
    keys = [k for k in ((by,) if by else ("condition", "task")) if all(k in r for r in records)]
    return keys[0] if keys else None


def grid_from_records(value: Any, by: str | None = None) -> Grid:
    """method -> group -> success Cell from per-combination records {method, <by>, successes, n}.

    Successes and trials are summed over the records of a group (e.g. over tasks and paraphrases),
    which is the pooled binomial rate with its s.e.
    """
    records = [r for r in _records(value) if "successes" in r and "n" in r]
    key = _by_key(records, by)
    if not records or key is None:
        return Grid({})
    counts: dict[str, dict[str, list[int]]] = {}
    for r in records:
        name = match(r["method"], METHODS) or str(r["method"])
        tally = counts.setdefault(name, {}).setdefault(str(r[key]), [0, 0])
        tally[0] += int(r["successes"])
        tally[1] += int(r["n"])
    return Grid(
        {
            m: {g: Cell.success_rate(k, n) for g, (k, n) in groups.items() if n > 0}
            for m, groups in counts.items()
        }
    )


def lengths_from_records(value: Any, by: str | None = None) -> Grid:
    """method -> group -> mean length Cell from records {method, <by>, lengths: [...]}."""
    records = [r for r in _records(value) if isinstance(r.get("lengths"), Sequence)]
    key = _by_key(records, by)
    if not records or key is None:
        return Grid({})
    pooled: dict[str, dict[str, list[float]]] = {}
    for r in records:
        name = match(r["method"], METHODS) or str(r["method"])
        pooled.setdefault(name, {}).setdefault(str(r[key]), []).extend(float(x) for x in r["lengths"])
    cells: dict[str, dict[str, Cell]] = {}
    for m, groups in pooled.items():
        for g, xs in groups.items():
            if not xs:
                continue
            mean = sum(xs) / len(xs)
            sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
            cells.setdefault(m, {})[g] = Cell(mean, sd / math.sqrt(len(xs)), len(xs))
    return Grid(cells)


def _grid(exp: Experiment | None, key: str, names: Mapping[str, Sequence[str]]) -> Grid:
    if exp is None:
        return Grid({})
    grid = _grid_from_series(exp.series.get(key), names)
    if not grid:
        grid = grid_from_records(exp.series.get(key))
    return grid if grid else grid_from_tables(exp.tables, names)


# -- E1 / E2 / E7: method x (condition | task) grids ------------------------------------------------------


def success_grid(exp: Experiment | None) -> Grid:
    """E1 / E2: method -> condition (or task) -> success Cell."""
    return _grid(exp, "success", METHODS)


def length_grid(exp: Experiment | None) -> Grid:
    """E7: method -> task (or condition) -> mean successful length Cell (control steps)."""
    if exp is None:
        return Grid({})
    grid = lengths_from_records(exp.series.get("lengths"))
    return grid if grid else _grid(exp, "length", METHODS)


_TAG = re.compile(r"^\s*(.*?)\s*\((id|ood)\b[^)]*\)\s*$", re.I)


def id_conditions(exp: Experiment | None, conditions: Sequence[str]) -> list[str]:
    """Conditions that are in distribution for the LFP (its training scene); the rest are OOD.

    In order: the ``id_conditions`` series; labels tagged "(ID)" / "(OOD)" in the experiment's tables
    (a bare name counts as ID when a table tags it so); the tabletop's LFP training scene, "viewpoint".
    """
    if exp is not None and isinstance(exp.series.get("id_conditions"), Sequence):
        named = {norm(c) for c in exp.series["id_conditions"]}
        return [c for c in conditions if norm(c) in named]
    tagged: dict[str, bool] = {}
    for table in exp.tables if exp is not None else ():
        for row in table.rows:
            if (m := _TAG.match(str(row[0]))) is not None:
                is_id = m.group(2).lower() == "id"
                tagged[norm(row[0])] = tagged[norm(m.group(1))] = is_id
    if tagged:
        return [c for c in conditions if tagged.get(norm(c), False)]
    return [c for c in conditions if norm(c) == norm(LFP_TRAIN_CONDITION)]


# -- E3: data scaling -------------------------------------------------------------------------------------


def scaling(exp: Experiment | None) -> dict[str, dict[str, dict[int, Cell]]]:
    """E3: method -> setting (nominal / visual / semantic) -> rollouts -> success Cell."""
    out: dict[str, dict[str, dict[int, Cell]]] = {}
    if exp is None:
        return out
    series = exp.series.get("scaling")
    if isinstance(series, Mapping):
        for method, settings in series.items():
            name = match(method, METHODS) or str(method)
            if not isinstance(settings, Mapping):
                continue
            for setting, points in settings.items():
                for p in points if isinstance(points, Sequence) else ():
                    if isinstance(p, Mapping) and "rollouts" in p and (c := as_cell(p)) is not None:
                        out.setdefault(name, {}).setdefault(str(setting), {})[int(p["rollouts"])] = c
    if out:
        return out
    # Tables: a method label, a text column naming the setting, and columns headed by rollout counts.
    for table in exp.tables:
        counts = {i: int(h) for i, h in enumerate(table.columns) if str(h).strip().isdigit()}
        if not counts:
            continue
        for row in table.rows:
            name = match(row[0], METHODS)
            if name is None:
                continue
            texts = [str(v) for i, v in enumerate(row[1:], 1) if i not in counts and isinstance(v, str)]
            setting = texts[0] if texts else "all"
            for i, k in counts.items():
                if i < len(row) and (c := as_cell(row[i])) is not None:
                    out.setdefault(name, {}).setdefault(setting, {})[k] = c
    return out


# -- E4: refusal ------------------------------------------------------------------------------------------

RATES = ("accuracy", "tpr", "fpr", "tnr", "fnr", "refusal_rate")
RATE_LABELS = {
    "accuracy": "Accuracy",
    "tpr": "TPR",
    "fpr": "FPR",
    "tnr": "TNR",
    "fnr": "FNR",
    "refusal_rate": "Refusal rate",
}


def confusion_rates(value: Any) -> dict[str, float]:
    """Rates from a confusion entry: either the rates themselves or the counts tp, fp, tn, fn."""
    if not isinstance(value, Mapping):
        return {}
    out = {k: float(value[k]) for k in RATES if isinstance(value.get(k), (int, float))}
    if all(isinstance(value.get(k), (int, float)) for k in ("tp", "fp", "tn", "fn")):
        tp, fp, tn, fn = (float(value[k]) for k in ("tp", "fp", "tn", "fn"))
        n, helpful, harmful = tp + fp + tn + fn, tp + fn, fp + tn

        def rate(a: float, b: float) -> float:
            return a / b if b else math.nan

        computed = {
            "accuracy": rate(tp + tn, n),
            "tpr": rate(tp, helpful),
            "fpr": rate(fp, harmful),
            "tnr": rate(tn, harmful),
            "fnr": rate(fn, helpful),
            "refusal_rate": rate(tn + fn, n),
        }
        out = {**computed, **out}
        out["n_harmful"] = harmful
        out["n"] = n
    return out


def confusion(exp: Experiment | None) -> dict[str, dict[str, float]]:
    """E4: method (RFT, CP) -> rate name -> value in [0, 1]."""
    out: dict[str, dict[str, float]] = {}
    if exp is None:
        return out
    series = exp.series.get("confusion")
    if isinstance(series, Mapping):
        for method, value in series.items():
            rates = confusion_rates(value)
            if rates:
                out[match(method, METHODS) or str(method)] = rates
    if out:
        return out
    for table in exp.tables:
        keys = [match(h, {k: (v,) for k, v in RATE_LABELS.items()}) for h in table.columns[1:]]
        if sum(k is not None for k in keys) < 3:
            continue
        headers = [norm(h) for h in table.columns]
        for row in table.rows:
            name = match(row[0], METHODS)
            if name is None:
                continue
            rates = {
                k: c.mean
                for k, v in zip(keys, row[1:], strict=False)
                if k is not None and (c := as_cell(v)) is not None
            }
            for h, v in zip(headers, row, strict=False):
                if h in ("harmful", "nharmful") and isinstance(v, (int, float)):
                    rates["n_harmful"] = float(v)
            if rates:
                out[name] = rates
    return out


def refusal_success(exp: Experiment | None) -> dict[str, Cell]:
    """E4: success of NR, RFT and CP."""
    if exp is None:
        return {}
    series = exp.series.get("success")
    if isinstance(series, Mapping):
        out = {match(k, METHODS) or str(k): c for k, v in series.items() if (c := as_cell(v)) is not None}
        if out:
            return out
    out = {}
    for table in exp.tables:
        cols = [norm(h) for h in table.columns]
        if not any(c.startswith(("success", "sr")) for c in cols[1:]):
            continue
        j = next(i for i, c in enumerate(cols) if i and c.startswith(("success", "sr")))
        for row in table.rows:
            name = match(row[0], METHODS)
            if name is not None and j < len(row) and (c := as_cell(row[j])) is not None:
                out[name] = c
        if out:
            return out
    return out


def refusal_fpr(exp: Experiment | None) -> dict[str, float]:
    """E4: FPR of each refusal variant (success-vs-FPR plot); NR steers always, so its FPR is 1."""
    if exp is None:
        return {}
    out: dict[str, float] = {}
    series = exp.series.get("fpr")
    if isinstance(series, Mapping):
        out = {
            match(k, METHODS) or str(k): float(v)
            for k, v in series.items()
            if isinstance(v, (int, float)) and math.isfinite(v)
        }
    for name, rates in confusion(exp).items():
        if name not in out and math.isfinite(rates.get("fpr", math.nan)):
            out[name] = rates["fpr"]
    if "NR" in refusal_success(exp) and "NR" not in out:
        out["NR"] = 1.0
    return out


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


def alpha_sweep(exp: Experiment | None) -> list[SweepPoint]:
    """E4: target α against empirical FPR over random calibration/test splits, sorted by α.

    Accepts the rows of ``vlasteer.calibration.alpha_sweep`` (``alpha``, ``fpr_mean``, ``fpr_se``,
    ``n_splits``), optionally with the per-split values ``fprs``, or ``fpr_sd``.
    """
    if exp is None:
        return []
    rows = exp.series.get("alpha_sweep")
    if isinstance(rows, Mapping) and "alpha" in rows:  # columns instead of rows
        keys = [k for k, v in rows.items() if isinstance(v, Sequence)]
        rows = [dict(zip(keys, vals, strict=False)) for vals in zip(*(rows[k] for k in keys), strict=False)]
    points = []
    for r in rows if isinstance(rows, Sequence) else ():
        if not isinstance(r, Mapping) or r.get("alpha") is None:
            continue
        splits = [float(x) for x in r.get("fprs", []) or [] if x is not None and math.isfinite(float(x))]
        mean = r.get("fpr_mean", r.get("fpr"))
        if splits:
            k = len(splits)
            mean = sum(splits) / k
            sd = math.sqrt(sum((x - mean) ** 2 for x in splits) / (k - 1)) if k > 1 else math.nan
            se = sd / math.sqrt(k) if k > 1 else math.nan
        else:
            if mean is None:
                continue
            k = int(r.get("n_splits", 0) or 0)
            se = float(r["fpr_se"]) if r.get("fpr_se") is not None else math.nan
            if r.get("fpr_sd") is not None:
                sd = float(r["fpr_sd"])
                se = sd / math.sqrt(k) if k > 0 and not math.isfinite(se) else se
            else:
                sd = se * math.sqrt(k) if k > 0 else math.nan
        margin = r.get("fpr_margin")
        margin = float(margin) if isinstance(margin, (int, float)) else math.nan
        points.append(SweepPoint(float(r["alpha"]), float(mean), sd, se, k, margin))
    return sorted(points, key=lambda p: p.alpha)


def target_alpha(exp: Experiment | None) -> float:
    value = exp.series.get("alpha") if exp is not None else None
    return float(value) if isinstance(value, (int, float)) else 0.1


# -- E5: search ablation ----------------------------------------------------------------------------------


def _variant_cells(series: Any) -> dict[str, Cell]:
    if not isinstance(series, Mapping):
        return {}
    return {
        match(k, SEARCH_VARIANTS) or str(k): c for k, v in series.items() if (c := as_cell(v)) is not None
    }


def ablation_kind(exp: Experiment | None) -> str:
    """E5's numbers: "distilled" (each variant's calibrated policy, closed loop: the paper's table),
    "replay" (each variant's ℓ* replayed open-loop), or "" when neither is there."""
    if exp is None:
        return ""
    distilled = exp.series.get("distilled")
    if isinstance(distilled, Mapping) and _variant_cells(distilled.get("success")):
        return "distilled"
    return "replay" if ablation(exp) else ""


def ablation(exp: Experiment | None) -> dict[str, Cell]:
    """E5: variant (open_loop, phrase, trajectory) -> success Cell; the distilled numbers when present."""
    if exp is None:
        return {}
    distilled = exp.series.get("distilled")
    if isinstance(distilled, Mapping) and (out := _variant_cells(distilled.get("success"))):
        return out
    if out := _variant_cells(exp.series.get("success")):
        return out
    for table in exp.tables:
        out = {}
        for row in table.rows:
            name = match(row[0], SEARCH_VARIANTS)
            cells = [c for v in row[1:] if (c := as_cell(v)) is not None]
            if name is not None and cells:
                out[name] = cells[0]
        if out:
            return out
    return {}


def ablation_refusal(exp: Experiment | None) -> dict[str, Cell]:
    """E5 distilled: variant -> fraction of episodes its gate refused ({} without the distilled run)."""
    if exp is None:
        return {}
    distilled = exp.series.get("distilled")
    if isinstance(distilled, Mapping):
        return _variant_cells(distilled.get("refusal"))
    return {}


# -- E6: latency ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LatencyRow:
    config: str
    vla_ms: Cell | None
    lfp_ms: Cell | None
    total_ms: Cell | None
    replan_hz: float | None


def latency(exp: Experiment | None) -> list[LatencyRow]:
    """E6: one row per configuration (VLA only, steered sync, steered async)."""
    if exp is None:
        return []
    rows = exp.series.get("latency")
    out = []
    for r in rows if isinstance(rows, Sequence) else ():
        if not isinstance(r, Mapping):
            continue

        def cell(key: str, r: Mapping = r) -> Cell | None:
            v = r.get(key)
            if isinstance(v, Mapping):
                return as_cell(v)
            if isinstance(v, (int, float)):
                return Cell(float(v), float(r.get(f"{key}_se", 0.0) or 0.0), int(r.get("n", 0) or 0))
            return None

        label = str(r.get("config", "?"))
        if r.get("mode") and norm(r["mode"]) not in norm(label):
            label += f" ({r['mode']})"
        total = cell("total_ms")
        hz = r.get("replan_hz")
        if hz is None and total is not None and total.mean > 0:
            hz = 1000.0 / total.mean
        out.append(
            LatencyRow(label, cell("vla_ms"), cell("lfp_ms"), total, None if hz is None else float(hz))
        )
    if out:
        return out
    for table in exp.tables:
        cols = [norm(h) for h in table.columns]
        idx = {
            key: next((i for i, c in enumerate(cols) if i and c.startswith(prefix)), None)
            for key, prefix in (("vla", "vla"), ("lfp", "lfp"), ("total", "total"), ("hz", "replan"))
        }
        if idx["total"] is None and idx["vla"] is None:
            continue
        for row in table.rows:

            def at(key: str, row: tuple = row, idx: dict = idx) -> Cell | None:
                i = idx[key]
                return as_cell(row[i]) if i is not None and i < len(row) else None

            hz = at("hz")
            out.append(LatencyRow(str(row[0]), at("vla"), at("lfp"), at("total"), hz.mean if hz else None))
        if out:
            return out
    return []


# -- E8: search efficiency --------------------------------------------------------------------------------


@dataclass(frozen=True)
class EfficiencyPoint:
    method: str
    scenario: str
    spent: float
    spent_se: float
    p_best: float
    p_best_se: float


def efficiency(exp: Experiment | None) -> list[EfficiencyPoint]:
    """E8: rollouts spent against P(the best candidate is chosen), per method and scenario."""
    if exp is None:
        return []
    rows = next((exp.series[k] for k in ("points", "rows", "synthetic") if k in exp.series), None)
    out = []
    for r in rows if isinstance(rows, Sequence) else ():
        if not isinstance(r, Mapping):
            continue
        spent = r.get("spent", r.get("rollouts"))
        p = r.get("p_best", r.get("hit"))
        if spent is None or p is None:
            continue
        out.append(
            EfficiencyPoint(
                str(r.get("method", "?")),
                str(r.get("scenario", "")),
                float(spent),
                float(r.get("spent_se", 0.0) or 0.0),
                float(p),
                float(r.get("p_best_se", r.get("hit_se", 0.0)) or 0.0),
            )
        )
    return out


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
    rows = exp.series.get("success_vs_fpr") if exp is not None else None
    out = []
    for r in rows if isinstance(rows, Sequence) else ():
        if not isinstance(r, Mapping):
            continue
        fpr, success = r.get("fpr"), r.get("success")
        if not isinstance(fpr, (int, float)) or not isinstance(success, (int, float)):
            continue
        if not (math.isfinite(fpr) and math.isfinite(success)):
            continue
        alpha = r.get("alpha")
        label = str(r.get("label") or (f"α={float(alpha):.2f}" if alpha is not None else "?"))
        out.append(
            CurvePoint(
                label,
                None if alpha is None else float(alpha),
                float(fpr),
                float(success),
                int(r.get("n", 0) or 0),
            )
        )
    return sorted(out, key=lambda p: (p.alpha is None, p.alpha or 0.0))
