"""Narrator backends: ``oracle`` (simulator ground truth) and ``vlm`` (a VLM over an OpenAI-compatible endpoint).

``make_narrator(NarratorConfig(kind=...))`` builds one from configuration.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field

from vlasteer.errors import check_name
from vlasteer.narrator import Narrator
from vlasteer.narrators.oracle import OracleNarrator
from vlasteer.narrators.vlm import VLMNarrator
from vlasteer.narrators.vlm import VLMNarratorConfig

KINDS = ("oracle", "vlm")


@dataclass(frozen=True)
class NarratorConfig:
    """Which narrator narrates D_exp into D_nar."""

    kind: str = "oracle"
    """"oracle" (simulator ground truth, built-in tabletop) or "vlm" (a VLM behind an OpenAI-compatible endpoint)."""
    vlm: VLMNarratorConfig = field(default_factory=VLMNarratorConfig)
    """Settings of the VLM narrator (used when kind is "vlm")."""

    def __post_init__(self) -> None:
        check_name("narrator kind", self.kind, KINDS)


def make_narrator(config: NarratorConfig) -> Narrator:
    if config.kind == "vlm":
        return VLMNarrator(config.vlm)
    return OracleNarrator()


__all__ = ["KINDS", "NarratorConfig", "OracleNarrator", "VLMNarrator", "VLMNarratorConfig", "make_narrator"]
