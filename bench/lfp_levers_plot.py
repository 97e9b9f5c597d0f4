"""Every π^SFT lever measured over training seeds, in one picture: per-seed differences and the t interval.

    python bench/lfp_levers_plot.py --out docs/images/lfp_levers.png
    python bench/lfp_levers_plot.py --row "my lever=OUT.json:ARM:REFERENCE" --out /tmp/levers.png

Each row is one ``bench/lfp_seeds.py`` result: an arm minus the arm it was paired with, on the same training
seeds. Its dots are the per-seed pooled differences (350 pairs each on the development block); its bar is
Student's t 95 % interval over those seeds, the interval that decides a lever (green: held, red:
contradicted, grey: not resolved). Without ``--row`` the rows are the levers on the 4e52d94 development base
(docs/lfp.md, "The LFP levers over training seeds"). It reads only the result files: nothing is rerun.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results"

DEFAULT_ROWS = (
    "a third on-policy round, vs two=lfp_seeds_r3_development.json:r3:default",
    "two rounds vs three (replication, seeds 14-25)=lfp_seeds_fit_target_look2_development.json:default:r3",
    "a fourth round, vs three=lfp_seeds_r4_development.json:r4:r3",
    "rounds of 400 steps, vs 200=lfp_seeds_steps400_development.json:steps400:r3",
    "weight average 0.98, vs two rounds=lfp_seeds_ema_development.json:ema:default",
    "fit rule, fresh seeds 8-13, vs three rounds=lfp_seeds_fit_target_fresh_development.json:fit:r3",
    "fit rule, seeds 14-25, vs three rounds=lfp_seeds_fit_target_look2_development.json:fit:r3",
    "a round the fitted LFP drives, vs the fit rule=lfp_seeds_fit_then_round_development.json:extra:fit",
    "the first view, vs three rounds=lfp_seeds_first_view_development.json:first:r3",
    "the first view in the first convolution, vs three rounds=lfp_seeds_first_view_channels_development.json:chan:r3",
    "the same, fresh seeds 15-21 (confirmation)=lfp_seeds_first_view_channels_fresh_development.json:chan:r3",
)
COLOURS = {"held": "#2ca02c", "contradicted": "#d62728", "not resolved": "#7f7f7f"}


@dataclass(frozen=True)
class Row:
    label: str
    per_seed: dict[str, float]
    """training seed -> pooled difference in pp."""
    mean: float
    lo: float
    hi: float
    verdict: str


def parse_row(spec: str, results: Path = RESULTS) -> Row:
    """``LABEL=FILE:ARM:REFERENCE`` -> the row, FILE relative to docs/results unless absolute."""
    label, sep, rest = spec.rpartition("=")
    parts = rest.split(":")
    if not sep or not label or len(parts) != 3:
        raise SystemExit(f"--row must be 'LABEL=FILE:ARM:REFERENCE', got {spec!r}")
    name, arm, reference = parts
    path = Path(name) if Path(name).is_absolute() else results / name
    if not path.is_file():
        raise SystemExit(
            f"--row {label!r}: no result file {path}; run bench/lfp_seeds.py --json {path} first"
        )
    data = json.loads(path.read_text())
    arms = data.get("arms", {})
    key = f"minus_{reference}"
    if arm not in arms or key not in arms[arm]:
        have = [f"{a}:{k[len('minus_') :]}" for a, v in arms.items() for k in v if k.startswith("minus_")]
        raise SystemExit(f"--row {label!r}: {path.name} has no {arm} - {reference}; it has {', '.join(have)}")
    d = arms[arm][key]
    over = d.get("over_seeds")
    if not over:
        raise SystemExit(
            f"--row {label!r}: {path.name} has one training seed; the t interval needs two or more"
        )
    return Row(
        label,
        {s: v["mean"] for s, v in d["per_seed"].items()},
        over["mean"],
        over["lo"],
        over["hi"],
        over["verdict"],
    )


def plot(rows: list[Row], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.5, 0.55 * len(rows) + 1.4))
    for i, row in enumerate(rows):
        y = len(rows) - 1 - i
        colour = COLOURS.get(row.verdict, COLOURS["not resolved"])
        ax.plot([row.lo, row.hi], [y, y], color=colour, lw=4, alpha=0.6, solid_capstyle="butt")
        ax.plot([row.mean], [y], "o", color=colour, ms=7)
        seeds = list(row.per_seed.values())
        ax.plot(seeds, [y + 0.22] * len(seeds), "|", color="black", ms=8, alpha=0.6)
        ax.text(
            max(row.hi, *seeds) + 0.6,
            y,
            f"{row.mean:+.1f} [{row.lo:+.1f}, {row.hi:+.1f}], n={len(seeds)}",
            va="center",
            fontsize=8,
        )
    ax.axvline(0, color="black", lw=0.8)
    ax.set_yticks(range(len(rows)), [r.label for r in reversed(rows)], fontsize=9)
    ax.set_xlabel("π^SFT success, arm − reference (pp)\nticks: training seeds; bar: t 95 % over seeds")
    ax.set_title("π^SFT levers over training seeds (development block)", fontsize=10)
    lo = min(min(r.lo, *r.per_seed.values()) for r in rows)
    hi = max(max(r.hi, *r.per_seed.values()) for r in rows)
    ax.set_xlim(lo - 1, hi + 8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> list[Row]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--row", action="append", default=[], help="LABEL=FILE:ARM:REFERENCE (repeatable)")
    ap.add_argument("--out", type=Path, default=Path("docs/images/lfp_levers.png"), help="the PNG to write")
    args = ap.parse_args(argv)
    rows = [parse_row(spec) for spec in (args.row or DEFAULT_ROWS)]
    path = plot(rows, args.out)
    for r in rows:
        print(f"{r.label}: {r.mean:+.1f} [{r.lo:+.1f}, {r.hi:+.1f}] {r.verdict} over {len(r.per_seed)} seeds")
    print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
