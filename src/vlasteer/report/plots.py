"""The report's figures, drawn with matplotlib (Agg backend) from the views in ``data.py``.

Each ``plot_*`` function writes one PNG and returns its path, or returns None when the experiment
has no numbers to draw (the report then says what is missing). Error bars are one standard error
unless a caption says otherwise (the reliability diagram's band is ± one s.d. over splits, as in
the paper).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import vlasteer.report.data as data
from vlasteer.results import Experiment

COLORS = {
    "VLA": "#7f7f7f",
    "VLA-SFT": "#bcbd22",
    "Base": "#9467bd",
    "SFT": "#17becf",
    "RFT": "#1f77b4",
    "CP": "#2ca02c",
    "NR": "#d62728",
}
DPI = 110


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.spines.top": False, "axes.spines.right": False})
    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _color(name: str, i: int) -> str:
    return COLORS.get(name, f"C{i % 10}")


def grouped_bars(
    grid: data.Grid,
    path: Path,
    *,
    ylabel: str,
    percent: bool,
    title: str,
    groups: Sequence[str] | None = None,
) -> Path | None:
    """Bars grouped by ``grid.inner`` (conditions or tasks), one bar per ``grid.outer`` (method)."""
    if not grid:
        return None
    plt = _pyplot()
    groups = list(groups or grid.inner)
    methods = grid.outer
    scale = 100.0 if percent else 1.0
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(min(10.0, max(6.0, 0.9 * len(groups) + 2.5)), 3.4))
    for i, m in enumerate(methods):
        xs, ys, es = [], [], []
        for j, g in enumerate(groups):
            c = grid.get(m, g)
            if c is not None:
                xs.append(j + (i - (len(methods) - 1) / 2) * width)
                ys.append(c.mean * scale)
                es.append((c.se or 0.0) * scale)
        ax.bar(xs, ys, width, yerr=es, capsize=2, label=m, color=_color(m, i), error_kw={"lw": 0.8})
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels([g.replace("_", " ") for g in groups], rotation=15 if len(groups) > 4 else 0)
    ax.set_ylabel(ylabel)
    if percent:
        ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize=8, frameon=False, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(fig, path)


def plot_e1(exp: Experiment | None, out: Path) -> Path | None:
    grid = data.success_grid(exp)
    ids = data.id_conditions(exp, grid.inner)
    groups = ids + [c for c in grid.inner if c not in ids]
    return grouped_bars(
        grid,
        out / "e1_success_by_condition.png",
        ylabel="success (%)",
        percent=True,
        title="E1: success by visual condition (± 1 s.e.)",
        groups=groups,
    )


def plot_e2(exp: Experiment | None, out: Path) -> Path | None:
    return grouped_bars(
        data.success_grid(exp),
        out / "e2_compose.png",
        ylabel="success (%)",
        percent=True,
        title="E2: Compose tasks (± 1 s.e.)",
    )


def plot_e3(exp: Experiment | None, out: Path) -> Path | None:
    curves = data.scaling(exp)
    if not curves:
        return None
    plt = _pyplot()
    settings: list[str] = []
    for by in curves.values():
        settings += [s for s in by if s not in settings]
    fig, axes = plt.subplots(1, len(settings), figsize=(3.0 * len(settings) + 0.5, 3.0), squeeze=False)
    for ax, setting in zip(axes[0], settings, strict=False):
        for i, (method, by) in enumerate(curves.items()):
            pts = sorted(by.get(setting, {}).items())
            if not pts:
                continue
            ax.errorbar(
                [k for k, _ in pts],
                [100 * c.mean for _, c in pts],
                yerr=[100 * c.se for _, c in pts],
                marker="o",
                capsize=3,
                label=method,
                color=_color(method, i),
            )
        ax.set_title(setting)
        ax.set_xlabel("successful rollouts for fine-tuning")
        ax.set_xticks(sorted({k for by in curves.values() for k in by.get(setting, {})}))
    axes[0][0].set_ylabel("success (%)")
    axes[0][-1].legend(frameon=False, fontsize=8)
    fig.suptitle("E3: data scaling (± 1 s.e.)", fontsize=10)
    return _save(fig, out / "e3_data_scaling.png")


def plot_e4(exp: Experiment | None, out: Path) -> Path | None:
    success, fpr, sweep = data.refusal_success(exp), data.refusal_fpr(exp), data.alpha_sweep(exp)
    points = [(m, success[m], fpr[m]) for m in success if m in fpr]
    curve = data.refusal_curve(exp)
    if not points and not sweep and not curve:
        return None
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(8.4, 3.4))
    placed: list[tuple[float, float]] = []

    def label(text: str, x: float, y: float) -> None:
        # Stack the labels of points that sit on top of each other instead of overprinting them.
        k = sum(abs(x - px) < 4 and abs(y - py) < 2 for px, py in placed)
        placed.append((x, y))
        left.annotate(text, (x, y), textcoords="offset points", xytext=(6, 4 - 10 * k), fontsize=7)

    if curve:
        line = [p for p in curve if p.alpha is not None]
        if line:
            left.plot(
                [100 * p.fpr for p in line],
                [100 * p.success for p in line],
                ".-",
                color="#aaaaaa",
                lw=1,
                label="calibrated at α = 0.05 … 0.40",
            )
    for i, (m, cell, x) in enumerate(points):
        left.errorbar(
            100 * x,
            100 * cell.mean,
            yerr=100 * cell.se,
            marker="o",
            ms=7,
            capsize=3,
            color=_color(m, i),
            label=m,
        )
        label(m, 100 * x, 100 * cell.mean)
    for p in curve:
        if p.alpha is None:  # reference points the stage computed on the evaluation episodes
            left.plot(100 * p.fpr, 100 * p.success, "s", color=_color(p.label, 0), ms=5, mfc="none")
            label(f"{p.label} (paired episodes)", 100 * p.fpr, 100 * p.success)
    if points or curve:
        if curve and left.get_legend_handles_labels()[0]:  # reference points alone have no labelled artist
            left.legend(frameon=False, fontsize=7, loc="lower left")
        left.set_xlabel("false positive rate (%)  (harmful steering)")
        left.set_ylabel("success (%)")
        left.set_xlim(-5, 105)
        left.set_title("success vs FPR (± 1 s.e.)")
    else:
        left.text(0.5, 0.5, "no success/FPR points in E4", ha="center", va="center", transform=left.transAxes)
        left.set_axis_off()
    if sweep:
        a = [p.alpha for p in sweep]
        m = [p.fpr_mean for p in sweep]
        sd = [p.fpr_sd if math.isfinite(p.fpr_sd) else 0.0 for p in sweep]
        hi = max(a + [x + s for x, s in zip(m, sd, strict=False)]) * 1.1
        right.plot([0, hi], [0, hi], "k--", lw=0.8, label="target (y = α)")
        right.fill_between(
            a,
            [x - s for x, s in zip(m, sd, strict=False)],
            [x + s for x, s in zip(m, sd, strict=False)],
            alpha=0.25,
            color="C0",
        )
        right.plot(a, m, "o-", color="C0", label="empirical FPR (mean ± s.d.)")
        right.set_xlim(0, hi)
        right.set_ylim(0, hi)
        right.set_xlabel("target α")
        right.set_ylabel("empirical FPR on test split")
        n = max((p.n_splits for p in sweep), default=0)
        right.set_title(f"reliability diagram ({n or '?'} random splits)")
        right.legend(frameon=False, fontsize=8, loc="upper left")
    else:
        right.text(0.5, 0.5, "no α sweep in E4", ha="center", va="center", transform=right.transAxes)
        right.set_axis_off()
    fig.suptitle("E4: refusal", fontsize=10)
    return _save(fig, out / "e4_refusal.png")


def plot_e6(exp: Experiment | None, out: Path) -> Path | None:
    rows = data.latency(exp)
    if not rows:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 0.45 * len(rows) + 1.6))
    labels = [r.config for r in rows]
    vla = [r.vla_ms.mean if r.vla_ms else 0.0 for r in rows]
    lfp = [r.lfp_ms.mean if r.lfp_ms else 0.0 for r in rows]
    if not any(vla) and not any(lfp):  # only totals are known
        vla = [r.total_ms.mean if r.total_ms else 0.0 for r in rows]
    total_se = [r.total_ms.se if r.total_ms else 0.0 for r in rows]
    # the rest of the wall time per round (environment, robot-clock waits) when the total is known
    rest = [
        max(0.0, r.total_ms.mean - v - lf) if r.total_ms else 0.0
        for r, v, lf in zip(rows, vla, lfp, strict=False)
    ]
    ys = range(len(rows))
    ax.barh(ys, vla, color=COLORS["VLA"], label="VLA")
    ax.barh(ys, lfp, left=vla, color=COLORS["RFT"], label="LFP on the critical path (+ gate)")
    left = [v + lf for v, lf in zip(vla, lfp, strict=False)]
    ax.barh(ys, rest, left=left, color="#dddddd", label="environment, clock wait", xerr=total_se, capsize=3)
    for y, r, x, o in zip(ys, rows, left, rest, strict=False):
        hz = f"  {r.replan_hz:.1f} Hz" if r.replan_hz else ""
        ax.text(x + o, y, hz, va="center", fontsize=8)
    ax.set_yticks(list(ys))
    ax.set_yticklabels(labels)
    ax.invert_yaxis()
    ax.set_xlabel("ms per replanning step (bar length: total wall time per round)")
    ax.set_title("E6: latency per replanning step (± 1 s.e. of the total)")
    ax.legend(frameon=False, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=3)
    return _save(fig, out / "e6_latency.png")


def plot_e7(exp: Experiment | None, out: Path) -> Path | None:
    return grouped_bars(
        data.length_grid(exp),
        out / "e7_length.png",
        ylabel="control steps",
        percent=False,
        title="E7: mean length of successful trajectories (± 1 s.e.)",
    )


def plot_e8(exp: Experiment | None, out: Path) -> Path | None:
    points = data.efficiency(exp)
    if not points:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 3.6))
    methods = list(dict.fromkeys(p.method for p in points))
    scenarios = list(dict.fromkeys(p.scenario for p in points))
    markers = "osD^vP*X"
    for i, method in enumerate(methods):
        for j, scenario in enumerate(scenarios):
            pts = [p for p in points if p.method == method and p.scenario == scenario]
            if not pts:
                continue
            ax.errorbar(
                [p.spent for p in pts],
                [p.p_best for p in pts],
                xerr=[p.spent_se for p in pts],
                yerr=[p.p_best_se for p in pts],
                fmt=markers[j % len(markers)],
                color=f"C{i % 10}",
                capsize=3,
                label=method if j == 0 else None,
            )
    if len(scenarios) > 1 or scenarios[0]:
        ax.set_title(
            "E8: search efficiency (markers: "
            + ", ".join(f"{markers[j % len(markers)]} {s}" for j, s in enumerate(scenarios))
            + ")"
        )
    else:
        ax.set_title("E8: search efficiency")
    ax.set_xlabel("rollouts spent per search")
    ax.set_ylabel("P(best candidate chosen)")
    ax.set_ylim(0, 1.05)
    ax.legend(frameon=False, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(fig, out / "e8_search_efficiency.png")


PLOTS = {
    "E1": plot_e1,
    "E2": plot_e2,
    "E3": plot_e3,
    "E4": plot_e4,
    "E6": plot_e6,
    "E7": plot_e7,
    "E8": plot_e8,
}
