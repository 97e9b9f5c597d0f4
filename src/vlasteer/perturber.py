"""The perturber seam: (language sequence ℓ_0:T, task, n) -> n rewritten sequences of the same length.

Interactive search (Phase 2) explores a local language set around the seed sequence that the SFT
policy produced: rewrites that keep the task's meaning but change its wording. Two modes, as in the
paper's ablation:

- ``"trajectory"``: one consistent rewrite of the whole sequence (the same phrase is rewritten the
  same way wherever it occurs);
- ``"phrase"``: each ℓ_t is rewritten independently of the others.

A seed sequence at replan granularity repeats each subtask instruction for many steps, so backends
work on its run-length segments (``segments``/``expand``) and every rewrite has exactly the seed's
length. Rewrites are distinct from each other and from the seed, non-empty and one line each. The
seed itself is not among them (the search adds it as a candidate if it wants it).

Backends: ``perturbers.grammar.GrammarPerturber`` (built-in paraphrase grammar, no model) and
``perturbers.llm.LLMPerturber`` (any LLM behind an OpenAI-compatible endpoint).
"""

from __future__ import annotations

from collections.abc import Iterable
from collections.abc import Sequence
from typing import Protocol
from typing import runtime_checkable

from vlasteer.errors import VlasteerError
from vlasteer.errors import check_name

MODES = ("trajectory", "phrase")

LanguageSequence = tuple[str, ...]


class PerturberError(VlasteerError):
    """A perturber could not produce usable rewrites; the message says why and what to change."""


@runtime_checkable
class Perturber(Protocol):
    def perturb(
        self, sequence: Sequence[str], task: str, n: int, *, mode: str = "trajectory", seed: int = 0
    ) -> list[LanguageSequence]:
        """Up to ``n`` distinct rewrites of ``sequence`` (each of its length) that keep the task ``task``'s meaning.

        ``task`` is the task description τ. ``seed`` makes the result reproducible where the backend can.
        """
        ...


def check_request(sequence: Sequence[str], n: int, mode: str) -> LanguageSequence:
    """Validate a perturb call; returns the sequence as a tuple of stripped strings."""
    check_name("perturbation mode", mode, MODES)
    if n < 1:
        raise PerturberError(f"n (rewrites wanted) must be >= 1, got {n}")
    if isinstance(sequence, str):
        raise PerturberError("sequence must be a list of instructions (one per replan step), not one string")
    seq = tuple(sequence)
    if not seq:
        raise PerturberError("sequence is empty; a seed sequence has one instruction per replan step")
    for t, phrase in enumerate(seq):
        if not isinstance(phrase, str) or not phrase.strip():
            raise PerturberError(f"instruction {t} of the seed sequence is empty or not a string: {phrase!r}")
    return tuple(p.strip() for p in seq)


def segments(sequence: Sequence[str]) -> tuple[list[str], list[int]]:
    """Run-length segments: (phrases, run lengths), e.g. [a, a, b] -> ([a, b], [2, 1])."""
    phrases: list[str] = []
    runs: list[int] = []
    for phrase in sequence:
        if phrases and phrases[-1] == phrase:
            runs[-1] += 1
        else:
            phrases.append(phrase)
            runs.append(1)
    return phrases, runs


def expand(phrases: Sequence[str], runs: Sequence[int]) -> LanguageSequence:
    """Inverse of ``segments``."""
    return tuple(p for p, r in zip(phrases, runs, strict=True) for _ in range(r))


def is_clean(phrase: object, max_chars: int = 300) -> bool:
    """A usable instruction: a non-empty one-line string of at most ``max_chars`` characters."""
    return (
        isinstance(phrase, str)
        and bool(phrase.strip())
        and "\n" not in phrase.strip()
        and "\r" not in phrase
        and len(phrase.strip()) <= max_chars
    )


def _key(sequence: Iterable[str]) -> tuple[str, ...]:
    return tuple(" ".join(p.lower().split()).rstrip(".") for p in sequence)


def distinct_rewrites(
    seed: Sequence[str], candidates: Iterable[Sequence[str]], n: int
) -> list[LanguageSequence]:
    """The first ``n`` candidates that differ (ignoring case, spacing, a final full stop) from the seed and each other."""
    seen = {_key(seed)}
    out: list[LanguageSequence] = []
    for candidate in candidates:
        key = _key(candidate)
        if key in seen:
            continue
        seen.add(key)
        out.append(tuple(p.strip() for p in candidate))
        if len(out) == n:
            break
    return out
