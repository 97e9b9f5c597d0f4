"""``vlasteer report --run DIR --summary``: the findings block, every claim with its interval and verdict.

The block is plain text made only from the run's stored results (no time stamps), so the README can
quote it verbatim and a reader can regenerate it: the run's preset and seed block first, then one
line per claim in the report's order.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

from vlasteer.report.claims import VERDICTS
from vlasteer.report.claims import Claim

IGNORED = ("run", "progress", "executor", "workers", "device", "seed", "seed_block")
"""Snapshot fields that say where and how a run ran, or which replicate it is, not what it measured: ignored
when naming its preset (the seed block, and a run seed other than 0, are stated beside the preset)."""


def preset_of(run_dir: Path) -> str:
    """The run's preset: as a final run recorded it (``RUN/final.json``), else the preset whose config
    equals ``RUN/config.json`` apart from where it ran, else "custom"."""
    final = run_dir / "final.json"
    if final.is_file():
        try:
            name = json.loads(final.read_text()).get("preset")
        except (OSError, ValueError):
            name = None
        if name:
            return str(name)
    if not (run_dir / "config.json").is_file():
        return "unknown (no config.json)"
    from vlasteer.phases.presets import PRESETS
    from vlasteer.phases.snapshot import load_snapshot

    try:
        snapshot = load_snapshot(run_dir / "config.json")
    except Exception as err:  # an unreadable snapshot must not sink the findings
        return f"unknown (config.json: {err})"

    def what(cfg) -> dict:
        data = dataclasses.asdict(cfg)
        return {k: v for k, v in data.items() if k not in IGNORED}

    mine = what(snapshot)
    for name, preset in PRESETS.items():
        if what(preset) == mine:
            return name
    return "custom (config.json matches no preset)"


def seed_block_of(run_dir: Path) -> str:
    """``seed_block`` of ``RUN/config.json`` (a snapshot without one ran on the evaluation block), and its run
    seed where that is not 0: ``development, run seed 2`` is another replicate of the same preset."""
    try:
        data = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return "unknown (no readable config.json)"
    block = str(data.get("seed_block", "evaluation"))
    seed = data.get("seed", 0)
    return block if not seed else f"{block}, run seed {seed}"


def lineage_note() -> str:
    """How many sealed runs this code's lineage has made, from the sealed-run ledger (``vlasteer.ledger``)."""
    from vlasteer.ledger import sealed_runs_in_lineage

    return sealed_runs_in_lineage().note


def provenance(run_dir: str | Path) -> str:
    """One line for the report's header: the run's preset and seed block, and the ledger's count."""
    run_dir = Path(run_dir)
    return f"preset: {preset_of(run_dir)}; seed block: {seed_block_of(run_dir)}; sealed-run ledger: {lineage_note()}"


def findings(run_dir: str | Path, claims: Sequence[Claim], experiments: Sequence[str]) -> str:
    """The findings block of ``run_dir`` for ``claims`` (``evaluate_claims`` of its experiments)."""
    run_dir = Path(run_dir)
    counts = {v: sum(c.verdict == v for c in claims) for v in VERDICTS}
    lines = [
        f"Findings of run {run_dir.name} (`vlasteer report --run {run_dir} --summary`)",
        f"preset: {preset_of(run_dir)}; seed block: {seed_block_of(run_dir)}; "
        f"experiments: {', '.join(experiments) or 'none'}",
        "claims: " + ", ".join(f"{counts[v]} {v}" for v in VERDICTS),
        "sealed-run ledger: " + lineage_note(),
        "",
    ]
    if (run_dir / "FIXTURE").exists():
        lines.insert(
            1, "SYNTHETIC FIXTURE: made-up numbers that exercise the report; nothing here is a measurement."
        )
    for c in claims:
        lines.append(f"- {c.id} [{c.verdict}] {c.statement} {c.evidence}")
    return "\n".join(lines) + "\n"
