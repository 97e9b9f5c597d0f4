"""The built-in paraphrase grammar: meaning-preserving rewrites of instruction sequences, no model needed.

Each instruction is parsed, with the vocabulary in ``data/grammar.json``, into clauses
(action, object noun phrases, relation, target noun phrase) joined by separators ("and", ", then").
A rewrite is a choice of *rules*: which template realises each action ("put X in Y" -> "place X
into Y"), which surface form names each object category ("marker" -> "pen"), which form each
spatial relation takes ("on" -> "on top of"), and compositional choices (the separator, "then";
merging "put A in B and put C in D" into "put A in B and C in D" or splitting it back; "both"; the
order of a coordination "A and B"; "put A and B on P" <-> "put A on P and B on P"; "pick up A and put it in B" <-> "... put A in B"; swapping two
independent "and" clauses). The instruction is then
re-generated from its parse under those rules.

Meaning is kept by construction: colours are never rewritten; an object category's forms name that
category only (the table is checked for clashes on load, and cubes/blocks, baskets/bins are kept
apart because the tabletop has both); spatial relations only trade forms within a relation
("left of" never becomes "right of"); clauses joined by "then" or sharing an object are never
reordered. Dropping a colour ("the green cube" -> "the cube") happens only when no other colour of
that category is mentioned in the sequence or the task description; a scene with an unmentioned
same-category distractor could still make that ambiguous, so ``drop_colors`` can turn it off.

Instructions the grammar cannot parse keep their structure; only the object forms in them are
swapped. ``trajectory`` mode draws one set of rules per rewrite and applies it to every
instruction; ``phrase`` mode draws rules independently for each ℓ_t. Rewrites cycle through varying
the verbs only, the nouns only, the structure only, and everything, like the paper's LLM recipe.
Everything is deterministic given ``seed``.

This module holds the perturber (``GrammarPerturber``, its ``GrammarConfig`` and the rule draws); the
vocabulary table and its load-time checks are in ``grammar_vocabulary.py``, the parse trees and the
parser / generator in ``grammar_parser.py``.
"""

from __future__ import annotations

import logging
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from vlasteer.errors import ConfigError
from vlasteer.perturber import LanguageSequence
from vlasteer.perturber import PerturberError
from vlasteer.perturber import check_request
from vlasteer.perturber import distinct_rewrites
from vlasteer.perturber import segments
from vlasteer.perturbers.grammar_parser import Grammar
from vlasteer.perturbers.grammar_parser import Rules
from vlasteer.perturbers.grammar_vocabulary import load_vocabulary

log = logging.getLogger(__name__)

KINDS = ("verbs", "nouns", "structure", "all")


@dataclass(frozen=True)
class GrammarConfig:
    """The built-in paraphrase grammar."""

    vocabulary: str = ""
    """Path of a grammar JSON replacing the built-in ``perturbers/data/grammar.json`` ('' = built-in)."""
    drop_colors: bool = True
    """Allow "the green cube" -> "the cube" when no other colour of that category is mentioned."""
    max_tries_per_rewrite: int = 60
    """Rule draws per wanted rewrite before the grammar settles for fewer distinct rewrites."""

    def __post_init__(self) -> None:
        if self.vocabulary and not Path(self.vocabulary).expanduser().is_file():
            raise ConfigError(
                f"vocabulary {self.vocabulary!r} does not exist; pass a grammar JSON file or ''"
            )
        if self.max_tries_per_rewrite < 1:
            raise ConfigError(f"max_tries_per_rewrite must be >= 1, got {self.max_tries_per_rewrite}")


@dataclass(frozen=True)
class _Inventory:
    """What a seed sequence contains that rules can vary."""

    actions: tuple[str, ...]
    categories: tuple[str, ...]
    relations: tuple[str, ...]
    droppable: tuple[str, ...]
    has_structure: bool
    coordinations: tuple[str, ...] = ()
    """Which of "split" / "merge" can change some instruction of the sequence."""
    pronouns: tuple[str, ...] = ()
    """Which of "expand" / "contract" can change some instruction of the sequence."""


class GrammarPerturber:
    """The built-in perturber: meaning-preserving rewrites from ``data/grammar.json``."""

    def __init__(self, config: GrammarConfig | None = None) -> None:
        self.config = config or GrammarConfig()
        self.grammar = Grammar(load_vocabulary(self.config.vocabulary))

    def perturb(
        self, sequence: Sequence[str], task: str, n: int, *, mode: str = "trajectory", seed: int = 0
    ) -> list[LanguageSequence]:
        seq = check_request(sequence, n, mode)
        unique = list(dict.fromkeys(seq))
        parsed = {p: self.grammar.parse(p) for p in unique}
        inventory = self._inventory(list(parsed.values()), task)
        rng = random.Random(seed)
        tries = self.config.max_tries_per_rewrite * n

        def candidates():
            for i in range(tries):
                kind = KINDS[i % len(KINDS)]
                if mode == "trajectory":
                    rules = self._draw(rng, inventory, kind)
                    rewrite = {p: self.grammar.realise(parsed[p], rules) for p in unique}
                    yield tuple(rewrite[p] for p in seq)
                else:
                    yield tuple(
                        self.grammar.realise(parsed[p], self._draw(rng, inventory, kind)) for p in seq
                    )

        out = distinct_rewrites(seq, candidates(), n)
        if not out:
            phrases, _ = segments(seq)
            raise PerturberError(
                f"the paraphrase grammar found no rewrite of {phrases[:3]}: it knows none of its words. Add the "
                "objects and verbs to a grammar JSON (GrammarConfig.vocabulary) or use the llm perturber"
            )
        if len(out) < n:
            log.warning(
                "the paraphrase grammar found only %d of the %d rewrites asked for of %s; its rules allow no more",
                len(out),
                n,
                segments(seq)[0][:3],
            )
        return out

    def _inventory(self, phrases: list, task: str) -> _Inventory:
        actions: dict[str, None] = {}
        categories: dict[str, None] = {}
        relations: dict[str, None] = {}
        colors: dict[str, set[str]] = {}
        structure = False
        for phrase in phrases:
            if not phrase.clauses:
                for match in self.grammar._lexical_re.finditer(phrase.text):
                    categories[self.grammar.vocab.form_category[match.group(1).lower()]] = None
                continue
            structure = structure or len(phrase.clauses) > 1
            for clause in phrase.clauses:
                actions[clause.action] = None
                if clause.relation:
                    relations[clause.relation] = None
                structure = structure or len(clause.objects) > 1
                for np in (*clause.objects, clause.target):
                    if np is None or np.pronoun:
                        continue
                    categories[np.category] = None
                    colors.setdefault(np.category, set()).add(np.color)
        # The task description counts too: "the cube" is ambiguous if it mentions a red and a green cube.
        task_phrase = self.grammar.parse(task) if task.strip() else None
        if task_phrase is not None:
            for clause in task_phrase.clauses:
                for np in (*clause.objects, clause.target):
                    if np is not None and not np.pronoun:
                        colors.setdefault(np.category, set()).add(np.color)
        droppable = ()
        if self.config.drop_colors:
            droppable = tuple(
                c for c, seen in colors.items() if c in categories and len(seen) == 1 and "" not in seen
            )
        coordinations = tuple(
            kind
            for kind, transform in (("split", Grammar._split), ("merge", Grammar._merge))
            if any(
                p.clauses and len(transform(list(p.clauses), list(p.separators))[0]) != len(p.clauses)
                for p in phrases
            )
        )
        pronouns = tuple(
            kind
            for kind, transform in (
                ("expand", Grammar._expand_pronouns),
                ("contract", Grammar._contract_pronouns),
            )
            if any(p.clauses and transform(list(p.clauses)) != list(p.clauses) for p in phrases)
        )
        return _Inventory(
            tuple(actions), tuple(categories), tuple(relations), droppable, structure, coordinations, pronouns
        )

    def _draw(self, rng: random.Random, inv: _Inventory, kind: str) -> Rules:
        v = self.grammar.vocab
        verbs = kind in ("verbs", "all")
        nouns = kind in ("nouns", "all")
        structure = kind in ("structure", "all")
        templates = {a: rng.choice(v.actions[a]) for a in inv.actions} if verbs else {}
        relations = {r: rng.choice(v.relations[r]) for r in inv.relations} if verbs else {}
        forms = {c: rng.choice(v.objects[c]) for c in inv.categories} if nouns else {}
        drop = frozenset(c for c in inv.droppable if rng.random() < 0.3) if nouns else frozenset()
        if not structure:
            return Rules(templates=templates, forms=forms, relations=relations, drop_color=drop)
        return Rules(
            templates=templates,
            forms=forms,
            relations=relations,
            drop_color=drop,
            separator=rng.choice(v.separators),
            gap=rng.choice([True, False]),
            both=rng.choice([True, False]),
            swap_coordination=rng.random() < 0.5,
            reorder=rng.random() < 0.5,
            coordinate=rng.choice([None, *inv.coordinations]),
            pronoun=rng.choice([None, *inv.pronouns]),
        )
