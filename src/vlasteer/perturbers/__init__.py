"""Perturber backends: ``grammar`` (built-in paraphrase grammar) and ``llm`` (an LLM over an OpenAI-compatible endpoint).

``make_perturber(PerturberConfig(kind=...))`` builds one from configuration.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field

from vlasteer.errors import ConfigError
from vlasteer.errors import check_name
from vlasteer.perturber import MODES
from vlasteer.perturber import Perturber
from vlasteer.perturbers.grammar import GrammarConfig
from vlasteer.perturbers.grammar import GrammarPerturber
from vlasteer.perturbers.llm import LLMPerturber
from vlasteer.perturbers.llm import LLMPerturberConfig

KINDS = ("grammar", "llm")


@dataclass(frozen=True)
class PerturberConfig:
    """Which perturber builds the local language set around a seed sequence."""

    kind: str = "grammar"
    """"grammar" (built-in paraphrase grammar) or "llm" (an LLM behind an OpenAI-compatible endpoint)."""
    num_rewrites: int = 16
    """N: rewrites per seed sequence (the paper's N = 16)."""
    mode: str = "trajectory"
    """"trajectory" (one consistent rewrite of the whole sequence) or "phrase" (each ℓ_t on its own; the ablation)."""
    grammar: GrammarConfig = field(default_factory=GrammarConfig)
    """Settings of the grammar perturber (used when kind is "grammar")."""
    llm: LLMPerturberConfig = field(default_factory=LLMPerturberConfig)
    """Settings of the LLM perturber (used when kind is "llm")."""

    def __post_init__(self) -> None:
        check_name("perturber kind", self.kind, KINDS)
        check_name("perturbation mode", self.mode, MODES)
        if self.num_rewrites < 1:
            raise ConfigError(f"num_rewrites must be >= 1, got {self.num_rewrites}")


def make_perturber(config: PerturberConfig) -> Perturber:
    if config.kind == "llm":
        return LLMPerturber(config.llm)
    return GrammarPerturber(config.grammar)


__all__ = [
    "KINDS",
    "GrammarConfig",
    "GrammarPerturber",
    "LLMPerturber",
    "LLMPerturberConfig",
    "PerturberConfig",
    "make_perturber",
]
