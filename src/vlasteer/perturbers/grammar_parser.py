"""The paraphrase grammar's parse trees, and the parser and generator over one vocabulary.

``Grammar.parse`` reads an instruction into clauses (``Clause``: action, object ``NounPhrase``s, relation,
target) joined by separators (a ``Phrase``); ``Grammar.realise`` writes a ``Phrase`` back out under one
rewrite's ``Rules`` (templates, object forms, relation forms and the compositional choices). The vocabulary
it reads is in ``grammar_vocabulary.py``; the perturber that draws the rules is in ``grammar.py``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import field
from dataclasses import replace
from itertools import pairwise

from vlasteer.perturbers.grammar_vocabulary import Vocabulary

PRONOUNS = ("it", "them")


@dataclass(frozen=True)
class NounPhrase:
    category: str = ""
    form: str = ""
    det: str = ""
    color: str = ""
    pronoun: str = ""

    def ref(self) -> tuple[str, str]:
        return (self.category, self.color)


@dataclass(frozen=True)
class Clause:
    action: str
    template: str
    """The template the clause was written with (kept when the verb is not rewritten); a gapped clause
    holds the template of the clause whose verb it borrows."""
    objects: tuple[NounPhrase, ...]
    both: bool = False
    relation: str = ""
    relation_form: str = ""
    target: NounPhrase | None = None
    gapped: bool = False
    """Written without its verb ("... and the red cube in the orange basket")."""

    def refs(self) -> set[tuple[str, str]]:
        refs = {np.ref() for np in self.objects if not np.pronoun}
        if self.target is not None and not self.target.pronoun:
            refs.add(self.target.ref())
        return refs

    def has_pronoun(self) -> bool:
        return any(np.pronoun for np in self.objects) or bool(self.target and self.target.pronoun)


@dataclass(frozen=True)
class Phrase:
    text: str
    """The original instruction."""
    clauses: tuple[Clause, ...]
    """Empty when the grammar could not parse it."""
    separators: tuple[str, ...]
    capitalised: bool
    period: bool


@dataclass(frozen=True)
class Rules:
    """One rewrite's choices; None / missing keys keep what the seed said."""

    templates: dict[str, str] = field(default_factory=dict)
    forms: dict[str, str] = field(default_factory=dict)
    relations: dict[str, str] = field(default_factory=dict)
    drop_color: frozenset[str] = frozenset()
    separator: str | None = None
    gap: bool | None = None
    both: bool | None = None
    swap_coordination: bool = False
    reorder: bool = False
    coordinate: str | None = None
    """"split": "put A and B on P" -> "put A on P and B on P"; "merge": the reverse; None: as written."""
    pronoun: str | None = None
    """"expand": "pick up A and put it in B" -> "... put A in B"; "contract": the reverse; None: as written."""


class Grammar:
    """Parser and generator over one vocabulary."""

    def __init__(self, vocabulary: Vocabulary) -> None:
        self.vocab = vocabulary
        v = vocabulary

        def alternation(words: Sequence[str]) -> str:
            return "|".join(re.escape(w) for w in sorted(words, key=len, reverse=True))

        self._form_re = alternation(v.form_category)
        color = alternation(v.colors) if v.colors else r"(?!x)x"
        det = alternation(v.determiners)
        self._np = (
            rf"(?:(?:(?P<{{p}}det>{det}) )?(?:(?P<{{p}}color>(?:{color})(?: and (?:{color}))?) )?"
            rf"(?P<{{p}}form>{self._form_re})|(?P<{{p}}pron>{'|'.join(PRONOUNS)}))"
        )
        self._rel = alternation(v.relation_class)
        self._clauses: list[tuple[str, str, re.Pattern[str], bool]] = []
        for action, templates in list(v.actions.items()) + list(v.parse_only.items()):
            for template in templates:
                self._clauses.append((action, template, self._template_regex(template), False))
        for action, templates in v.actions.items():
            if any("{target}" in t for t in templates):
                self._clauses.append(
                    (action, "{obj} {rel} {target}", self._template_regex("{obj} {rel} {target}"), True)
                )
        self._sep_re = re.compile(
            "(" + "|".join(re.escape(s) for s in sorted({*v.separators, ", "}, key=len, reverse=True)) + ")"
        )
        self._lexical_re = re.compile(rf"\b({self._form_re})(s|es)?\b", re.IGNORECASE)

    def _template_regex(self, template: str) -> re.Pattern[str]:
        parts = re.split(r"(\{obj\}|\{rel\}|\{target\})", template)
        out = []
        for part in parts:
            if part == "{obj}":
                out.append(rf"(?P<both>both )?{self._np.format(p='o1')}(?: and {self._np.format(p='o2')})?")
            elif part == "{target}":
                out.append(self._np.format(p="t"))
            elif part == "{rel}":
                out.append(rf"(?P<rel>{self._rel})")
            else:
                out.append(re.escape(part))
        return re.compile("".join(out))

    # -- parsing ------------------------------------------------------------------------------

    def parse(self, text: str) -> Phrase:
        stripped = text.strip()
        period = stripped.endswith(".")
        body = " ".join(stripped.rstrip(".").split()).lower()
        capitalised = stripped[:1].isupper()
        pieces = self._sep_re.split(body)  # [clause, sep, clause, sep, ...]
        parsed = self._group(pieces, 0, {})
        if parsed is None:
            return Phrase(text, (), (), capitalised, period)
        clauses, separators = parsed
        if any(c.gapped and c.action != p.action for p, c in pairwise(clauses)):
            # "pick up A and B in C" borrows no verb that fits; rewriting it could lose the target.
            return Phrase(text, (), (), capitalised, period)
        # A gapped clause borrows the verb of the clause before it; record that verb's template so that
        # un-gapping (or moving it first) can say it.
        for i in range(1, len(clauses)):
            if clauses[i].gapped:
                clauses[i] = replace(clauses[i], template=clauses[i - 1].template)
        return Phrase(text, tuple(clauses), tuple(separators), capitalised, period)

    def _group(
        self, pieces: list[str], start: int, memo: dict[int, tuple[list[Clause], list[str]] | None]
    ) -> tuple[list[Clause], list[str]] | None:
        # Clauses may contain a separator ("put both A and B in C"), so try every grouping of pieces;
        # memoised on the start piece, so a long line costs O(pieces^2) matches, not 2^pieces.
        if start in memo:
            return memo[start]
        found = None
        for end in range(start, len(pieces), 2):
            clause = self._clause("".join(pieces[start : end + 1]), first=start == 0)
            if clause is None:
                continue
            if end + 1 == len(pieces):
                found = ([clause], [])
                break
            rest = self._group(pieces, end + 2, memo)
            if rest is not None:
                found = ([clause, *rest[0]], [pieces[end + 1], *rest[1]])
                break
        memo[start] = found
        return found

    def _clause(self, text: str, first: bool) -> Clause | None:
        for action, template, pattern, gapped in self._clauses:
            if gapped and first:
                continue
            match = pattern.fullmatch(text)
            if match is None:
                continue
            groups = match.groupdict()
            objects = [self._noun_phrase(groups, "o1")]
            if groups.get("o2form") or groups.get("o2pron"):
                objects.append(self._noun_phrase(groups, "o2"))
            target = self._noun_phrase(groups, "t") if "{target}" in template else None
            relation_form = groups.get("rel") or ""
            return Clause(
                action=action,
                template=template,
                objects=tuple(objects),
                both=bool(groups.get("both")),
                relation=self.vocab.relation_class.get(relation_form, ""),
                relation_form=relation_form,
                target=target,
                gapped=gapped,
            )
        return None

    def _noun_phrase(self, groups: dict[str, str | None], prefix: str) -> NounPhrase:
        pronoun = groups.get(f"{prefix}pron") or ""
        if pronoun:
            return NounPhrase(pronoun=pronoun)
        form = groups.get(f"{prefix}form") or ""
        return NounPhrase(
            category=self.vocab.form_category[form],
            form=form,
            det=groups.get(f"{prefix}det") or "",
            color=groups.get(f"{prefix}color") or "",
        )

    # -- generation ---------------------------------------------------------------------------

    def realise(self, phrase: Phrase, rules: Rules) -> str:
        if not phrase.clauses:
            return self._lexical(phrase.text, rules)
        clauses = list(phrase.clauses)
        seps = list(phrase.separators)
        if rules.coordinate == "split":
            clauses, seps = self._split(clauses, seps)
        elif rules.coordinate == "merge":
            clauses, seps = self._merge(clauses, seps)
        if rules.pronoun == "expand":
            clauses = self._expand_pronouns(clauses)
        elif rules.pronoun == "contract":
            clauses = self._contract_pronouns(clauses)
        separators = [rules.separator or s for s in seps]
        if rules.reorder and len(clauses) == 2 and self._independent(clauses[0], clauses[1], seps[0]):
            first, second = clauses
            clauses = [replace(second, gapped=False), replace(first, gapped=second.gapped)]
            # "A and B" fixes no order; the swapped rewrite must not fix one either ("B, then A").
            separators = [s if "then" not in s else " and " for s in separators]
        parts = []
        for i, clause in enumerate(clauses):
            can_gap = i > 0 and clause.action == clauses[i - 1].action and clause.target is not None
            gapped = clause.gapped if rules.gap is None else rules.gap
            gapped = gapped and can_gap and not clause.has_pronoun()
            parts.append(self._clause_text(clause, rules, gapped))
        text = parts[0]
        for separator, part in zip(separators, parts[1:], strict=False):
            text += separator + part
        if phrase.capitalised:
            text = text[:1].upper() + text[1:]
        return text + ("." if phrase.period else "")

    @staticmethod
    def _independent(a: Clause, b: Clause, separator: str) -> bool:
        return (
            a.action == b.action == "place"
            and "then" not in separator
            and not a.has_pronoun()
            and not b.has_pronoun()
            and not (a.refs() & b.refs())
        )

    @staticmethod
    def _expand_pronouns(clauses: list[Clause]) -> list[Clause]:
        """ "pick up A and put it in B" -> "pick up A and put A in B": "it" right after picking one thing up."""
        out = list(clauses)
        for i in range(1, len(out)):
            prev, clause = out[i - 1], out[i]
            if (
                prev.action == "pick"
                and len(prev.objects) == 1
                and not prev.objects[0].pronoun
                and len(clause.objects) == 1
                and clause.objects[0].pronoun == "it"
            ):
                out[i] = replace(clause, objects=prev.objects)
        return out

    @staticmethod
    def _contract_pronouns(clauses: list[Clause]) -> list[Clause]:
        """ "pick up A and put A in B" -> "pick up A and put it in B"."""
        out = list(clauses)
        for i in range(1, len(out)):
            prev, clause = out[i - 1], out[i]
            if (
                prev.action == "pick"
                and clause.action != "pick"
                and len(prev.objects) == len(clause.objects) == 1
                and not prev.objects[0].pronoun
                and not clause.objects[0].pronoun
                and clause.objects[0].ref() == prev.objects[0].ref()
            ):
                out[i] = replace(clause, objects=(NounPhrase(pronoun="it"),), gapped=False)
        return out

    @staticmethod
    def _split(clauses: list[Clause], seps: list[str]) -> tuple[list[Clause], list[str]]:
        """ "put A and B on P" -> "put A on P and B on P" (same action, relation and target for each)."""
        out: list[Clause] = []
        out_seps: list[str] = []
        for i, clause in enumerate(clauses):
            if i > 0:
                out_seps.append(seps[i - 1])
            if len(clause.objects) == 2 and clause.target is not None and not clause.has_pronoun():
                first, second = clause.objects
                out.append(replace(clause, objects=(first,), both=False))
                out.append(replace(clause, objects=(second,), both=False, gapped=True))
                out_seps.append(" and ")
            else:
                out.append(clause)
        return out, out_seps

    @staticmethod
    def _merge(clauses: list[Clause], seps: list[str]) -> tuple[list[Clause], list[str]]:
        """ "put A on P and put B on P" -> "put A and B on P": only for "and", one object each, the same target."""
        out = [clauses[0]]
        out_seps: list[str] = []
        for clause, sep in zip(clauses[1:], seps, strict=True):
            prev = out[-1]
            if (
                "then" not in sep
                and prev.action == clause.action
                and prev.target is not None
                and clause.target is not None
                and prev.relation == clause.relation
                and prev.target.ref() == clause.target.ref()
                and len(prev.objects) == len(clause.objects) == 1
                and not prev.has_pronoun()
                and not clause.has_pronoun()
            ):
                out[-1] = replace(prev, objects=(*prev.objects, *clause.objects))
            else:
                out.append(clause)
                out_seps.append(sep)
        return out, out_seps

    def _clause_text(self, clause: Clause, rules: Rules, gapped: bool) -> str:
        template = "{obj} {rel} {target}" if gapped else rules.templates.get(clause.action, clause.template)
        objects = list(clause.objects)
        if rules.swap_coordination and len(objects) == 2 and not any(o.pronoun for o in objects):
            objects.reverse()
        both = clause.both if rules.both is None else rules.both
        obj_text = " and ".join(self._np_text(o, rules) for o in objects)
        if both and len(objects) == 2:
            obj_text = "both " + obj_text
        relation = rules.relations.get(clause.relation, clause.relation_form)
        target = self._np_text(clause.target, rules) if clause.target is not None else ""
        return template.format(obj=obj_text, rel=relation, target=target)

    def _np_text(self, np: NounPhrase, rules: Rules) -> str:
        if np.pronoun:
            return np.pronoun
        form = rules.forms.get(np.category, np.form)
        color = "" if np.category in rules.drop_color else np.color
        det = np.det or ("the" if color or np.category in rules.drop_color else "")
        if color:
            return " ".join(w for w in (det, color, form) if w)
        if det in ("a", "an"):  # the form may now start with a different sound
            det = "an" if form[:1] in "aeiou" else "a"
        return " ".join(w for w in (det, form) if w)

    def _lexical(self, text: str, rules: Rules) -> str:
        def swap(match: re.Match[str]) -> str:
            category = self.vocab.form_category[match.group(1).lower()]
            form = rules.forms.get(category, match.group(1))
            plural = match.group(2) or ""
            if plural and (" of " in form or form.endswith("s")):
                return match.group(0)  # "bag of chips" + "s" is not a plural; keep what was written
            return form + plural

        return self._lexical_re.sub(swap, text.strip())
