"""E8 on the tabletop, the picture: rollouts spent against the chance of choosing a near-best arm, one point
per search method pooled over problems (``search_replay.analyse``'s rows; ``bench/search_efficiency_tabletop.py``)."""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def plot(rows: Sequence[Mapping[str, Any]], path: str | Path, *, main_measure: str, title: str) -> Path:
    """Rollouts spent against P(within ε) (or P(best)) per method, pooled over problems."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"successive_halving": "tab:blue", "lucb": "tab:orange", "elimination": "tab:green"}
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for r in (r for r in rows if r["problem"] == "all"):
        ax.errorbar(
            r["spent"],
            r[main_measure],
            xerr=r["spent_se"],
            yerr=r[f"{main_measure}_se"],
            fmt="o",
            color=colours[r["family"]],
            capsize=3,
        )
        ax.annotate(
            r["method"],
            (r["spent"], r[main_measure]),
            fontsize=6.5,
            xytext=(4, 3),
            textcoords="offset points",
        )
    for family, colour in colours.items():
        ax.plot([], [], "o", color=colour, label=family)
    ax.set_xlabel("candidate rollouts spent per search (mean over problems)")
    ax.set_ylabel(
        "P(chosen within 0.05 of the true best)" if main_measure == "good" else "P(true best chosen)"
    )
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
