"""Perturber backends: ``grammar`` (built-in paraphrase grammar) and ``llm`` (an LLM over an OpenAI-compatible endpoint).

``make_perturber(config)`` builds the one a run's ``search`` config names (``phases.schema.SearchConfig``);
the search stage (``phases/search.py``) perturbs through it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlasteer.errors import check_name
from vlasteer.perturber import Perturber
from vlasteer.perturbers.grammar import GrammarConfig
from vlasteer.perturbers.grammar import GrammarPerturber
from vlasteer.perturbers.llm import LLMPerturber
from vlasteer.perturbers.llm import LLMPerturberConfig

if TYPE_CHECKING:
    from vlasteer.phases.schema import SearchConfig

KINDS = ("grammar", "llm")


def make_perturber(config: SearchConfig) -> Perturber:
    """The perturber ``config.perturber`` names; the LLM one talks to ``config.endpoint`` / ``config.model``."""
    if check_name("perturber", config.perturber, KINDS) == "llm":
        return LLMPerturber(LLMPerturberConfig(chat=config.chat_config()))
    return GrammarPerturber()


__all__ = [
    "KINDS",
    "GrammarConfig",
    "GrammarPerturber",
    "LLMPerturber",
    "LLMPerturberConfig",
    "make_perturber",
]
