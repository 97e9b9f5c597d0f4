"""Narrator backends: ``oracle`` (simulator ground truth) and ``vlm`` (a VLM over an OpenAI-compatible endpoint).

``make_narrator(config)`` builds the one a run's ``narrate`` config names (``phases.schema.NarrateConfig``);
stage 2 (``phases/narrate.py``) and the on-policy rounds narrate through it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlasteer.errors import check_name
from vlasteer.narrator import Narrator
from vlasteer.narrators.oracle import OracleNarrator
from vlasteer.narrators.vlm import VLMNarrator
from vlasteer.narrators.vlm import VLMNarratorConfig

if TYPE_CHECKING:
    from vlasteer.phases.schema import NarrateConfig

KINDS = ("oracle", "vlm")


def make_narrator(config: NarrateConfig) -> Narrator:
    """The narrator ``config.narrator`` names; the VLM one talks to ``config.endpoint`` / ``config.model``."""
    if check_name("narrator", config.narrator, KINDS) == "vlm":
        return VLMNarrator(VLMNarratorConfig(chat=config.chat_config()))
    return OracleNarrator()


__all__ = ["KINDS", "OracleNarrator", "VLMNarrator", "VLMNarratorConfig", "make_narrator"]
