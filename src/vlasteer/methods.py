"""The evaluated methods: one table of names and display labels, shared by the config, evaluate and the report.

A method's name is what configs and result records carry (``evaluate.methods``, ``Episodes.method``);
its label is what tables and claims print. Nothing else spells a method: readers look a record's name up
here and never parse a label back. This module imports nothing from vlasteer, so the config schema,
the stages and the report can all import it without a cycle.
"""

from __future__ import annotations

METHODS: dict[str, str] = {
    "vla": "VLA",
    "vla_sft": "VLA-SFT",
    "base": "Base",
    "sft": "SFT",
    "rft": "RFT",
    "cp": "CP",
    "nr": "NR",
}
"""name -> label: π^VLA (task instruction), π^VLA-SFT (the VLA fine-tuned on D_RFT), π^Base (the untuned
LFP, closed loop), π^SFT, π^RFT (gated at ψ ≥ 0), π^CP (gated at the calibrated q̂), π^NR (never refuses)."""

NAMES: tuple[str, ...] = tuple(METHODS)
"""Every method name, in table order."""

GATED: tuple[str, ...] = ("rft", "cp")
"""Methods whose gate can refuse: a refused episode is the VLA's episode on the same seed."""


def label(method: str) -> str:
    """The display label of ``method``; an unknown name is a ``KeyError`` naming the known ones."""
    try:
        return METHODS[method]
    except KeyError:
        raise KeyError(f"unknown method {method!r}; methods are {', '.join(NAMES)}") from None
