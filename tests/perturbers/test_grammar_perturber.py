"""The built-in paraphrase grammar: distinct, deterministic, same-length rewrites that keep the task's meaning."""

from __future__ import annotations

import json
import re

import pytest

from vlasteer.errors import ConfigError
from vlasteer.errors import UnknownNameError
from vlasteer.perturber import Perturber
from vlasteer.perturber import PerturberError
from vlasteer.perturbers import make_perturber
from vlasteer.perturbers.grammar import GrammarConfig
from vlasteer.perturbers.grammar import GrammarPerturber
from vlasteer.phases.schema import SearchConfig

COLOURS = {
    "red",
    "green",
    "blue",
    "orange",
    "yellow",
    "purple",
    "pink",
    "white",
    "black",
    "brown",
    "grey",
    "cyan",
}
SORT_TASK = "put the green cube in the blue basket and the red cube in the orange basket"
SORT_SEQ = (
    ["pick up the green cube"] * 3
    + ["put the green cube in the blue basket"] * 2
    + ["pick up the red cube"] * 3
    + ["put the red cube in the orange basket"] * 2
)


def words(text: str) -> set[str]:
    return set(re.findall(r"[a-z]+", text.lower()))


@pytest.fixture(scope="module")
def grammar() -> GrammarPerturber:
    return GrammarPerturber()


def test_n_distinct_rewrites_of_the_seeds_length(grammar):
    rewrites = grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=0)
    assert isinstance(grammar, Perturber)
    assert len(rewrites) == 16
    assert len(set(rewrites)) == 16
    assert tuple(SORT_SEQ) not in rewrites
    for rewrite in rewrites:
        assert len(rewrite) == len(SORT_SEQ)
        assert all(p.strip() and "\n" not in p for p in rewrite)


def test_deterministic_per_seed(grammar):
    a = grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=3)
    assert a == grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=3)
    assert a == GrammarPerturber().perturb(SORT_SEQ, SORT_TASK, 16, seed=3)  # not tied to an instance
    assert a != grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=4)


def test_rewrites_vary_verbs_nouns_and_both(grammar):
    rewrites = grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=0)
    seed_words = words(" ".join(SORT_SEQ))
    verb_only = noun_only = both = 0
    for rewrite in rewrites:
        new = words(" ".join(rewrite)) - seed_words
        verbs = (
            bool(new & {"place", "set", "grab", "lift", "take", "into", "inside"}) or "pick the" in rewrite[0]
        )
        nouns = bool(new & {"toy", "wicker"})
        verb_only += verbs and not nouns
        noun_only += nouns and not verbs
        both += verbs and nouns
    assert verb_only >= 2
    assert noun_only >= 2
    assert both >= 2


def test_trajectory_mode_is_consistent_and_phrase_mode_is_independent(grammar):
    for rewrite in grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=0, mode="trajectory"):
        # The same seed phrase is rewritten the same way everywhere, and so is every object reference.
        assert len(set(rewrite[0:3])) == 1
        assert len(set(rewrite[3:5])) == 1
        cube_forms = {m for p in rewrite for m in re.findall(r"green (\w+(?: cube)?)", p)}
        assert len(cube_forms) == 1
    phrase = grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=0, mode="phrase")
    assert len(set(phrase)) == 16
    assert all(len(r) == len(SORT_SEQ) for r in phrase)
    assert any(len(set(r[0:3])) > 1 for r in phrase)  # repeated seed phrases rewritten independently
    assert set(phrase) != set(grammar.perturb(SORT_SEQ, SORT_TASK, 16, seed=0))


def _check_meaning(seed_phrase: str, rewrite: str, grammar: GrammarPerturber) -> None:
    # Colours never change: every colour said was said by the seed, and for the same kind of object.
    assert words(rewrite) & COLOURS <= words(seed_phrase) & COLOURS, (seed_phrase, rewrite)
    seed_parse, new_parse = grammar.grammar.parse(seed_phrase), grammar.grammar.parse(rewrite)
    if not seed_parse.clauses:
        return
    assert new_parse.clauses, f"a rewrite of a parsed phrase must parse: {rewrite!r}"

    def content(parse):
        refs, acts = set(), []
        for c in parse.clauses:
            acts.append((c.action, c.relation))
            for np in (*c.objects, c.target):
                if np is not None and not np.pronoun:
                    refs.add((np.category, np.color))
        return refs, set(acts)

    seed_refs, seed_acts = content(seed_parse)
    new_refs, new_acts = content(new_parse)
    assert new_acts == seed_acts, (seed_phrase, rewrite)  # same actions, same spatial relations
    assert {c for c, _ in new_refs} == {c for c, _ in seed_refs}, (seed_phrase, rewrite)  # same kinds
    for category, colour in new_refs:  # a colour may be dropped where unambiguous, never changed
        assert (category, colour) in seed_refs or colour == "", (seed_phrase, rewrite)


def test_meaning_is_kept_on_every_tabletop_task(grammar):
    from vlasteer.envs import tabletop

    for task in tabletop.TASKS.values():
        sequence = [s for s in task.subtasks for _ in range(2)]
        for mode in ("trajectory", "phrase"):
            rewrites = grammar.perturb(sequence, task.instruction, 16, seed=1, mode=mode)
            assert len(rewrites) == 16, task.name
            for rewrite in rewrites:
                for seed_phrase, new in zip(sequence, rewrite, strict=True):
                    _check_meaning(seed_phrase, new, grammar)
        for phrase in [task.instruction, *task.paraphrases.values()]:
            for (new,) in grammar.perturb([phrase], task.instruction, 8, seed=2):
                _check_meaning(phrase, new, grammar)


def test_a_green_cube_stays_a_green_cube(grammar):
    for (new,) in grammar.perturb([SORT_TASK], SORT_TASK, 16, seed=0):
        # Colours stay attached to their objects, and the cube/basket kinds never turn into block/bin.
        assert re.search(r"green (toy )?cube", new)
        assert re.search(r"red (toy )?cube", new)
        assert "blue" in new
        assert "orange" in new
        assert not words(new) & {"block", "brick", "bin", "tub"}
        green_target = re.search(r"green (?:toy )?cube (?:in|into|inside) the (\w+)", new)
        assert green_target is None or green_target.group(1) == "blue"
        # Two cubes are mentioned, so "the cube" would be ambiguous: colours are never dropped here.
        assert not re.search(r"the (toy )?cube", new)


def test_spatial_relations_and_then_order_are_kept(grammar):
    plate = "put the brown chips to the right of the plate"
    for (new,) in grammar.perturb([plate], plate, 16, seed=0):
        assert "right" in new
        assert "left" not in new
    mug = "place the green cube in the blue mug then the blue mug in the orange basket"
    for (new,) in grammar.perturb([mug], mug, 16, seed=0):
        clauses = grammar.grammar.parse(new).clauses
        assert clauses[0].objects[0].category == "cube"  # "then" fixes the order: never reordered
        assert clauses[-1].target.category == "basket"


def test_compositional_rewrites_appear(grammar):
    rewrites = [r[0] for r in grammar.perturb([SORT_TASK], SORT_TASK, 16, seed=0)]
    assert any(" then " in r for r in rewrites)  # "then"
    assert any(
        re.search(r"(and|then|,) (put|place|set) the ", r) for r in rewrites
    )  # split the gapped clause
    swapped = [r for r in rewrites if r.index("red") < r.index("green")]
    assert swapped  # independent "and" clauses reordered ...
    assert all("then" not in r for r in swapped)  # ... without imposing the new order
    split = "put the marker on the plate and put the green block on the plate"
    merged = [r[0] for r in grammar.perturb([split], split, 16, seed=0)]
    # Merged: the second clause borrows the first one's verb, or both objects share one clause.
    assert any(re.search(r"on(to| top of)? the (plate|dish)(,| and| then)+ the ", r) for r in merged)
    assert any(
        re.search(r"^\w+ (both )?the (marker|pen|marker pen) and the green [\w ]+ on", r) for r in merged
    )
    together = "place the marker and the green block on the plate"
    split = [r[0] for r in grammar.perturb([together], together, 16, seed=0)]
    assert any(
        re.search(r"the (marker|pen|marker pen) on\S* .*the (plate|dish).* the green", r) for r in split
    )


def test_colour_dropped_only_when_unambiguous(grammar):
    seq = ["pick up the white mug", "put the white mug on the plate"]
    rewrites = grammar.perturb(seq, "put the white mug on the plate", 16, seed=0)
    assert any("white" not in r[0] for r in rewrites)
    assert GrammarPerturber(GrammarConfig(drop_colors=False)).perturb(seq, seq[1], 16, seed=0) != rewrites
    for rewrite in GrammarPerturber(GrammarConfig(drop_colors=False)).perturb(seq, seq[1], 16, seed=0):
        assert all("white" in p for p in rewrite)


def test_unparsed_phrases_swap_only_object_forms_and_unknown_words_fail(grammar):
    odd = "sort the marker into the bowl that matches it"
    rewrites = [r[0] for r in grammar.perturb([odd], odd, 4, seed=0)]
    assert rewrites
    assert all(r.startswith("sort the ") and r.endswith(" that matches it") for r in rewrites)
    with pytest.raises(PerturberError, match="knows none of its words"):
        grammar.perturb(["wiggle vigorously"], "wiggle", 4)


def test_bad_requests_are_clear_errors(grammar):
    with pytest.raises(PerturberError, match=r"n .* must be >= 1"):
        grammar.perturb(SORT_SEQ, SORT_TASK, 0)
    with pytest.raises(PerturberError, match="not one string"):
        grammar.perturb("pick up the green cube", SORT_TASK, 4)
    with pytest.raises(PerturberError, match=r"instruction 1 .* empty"):
        grammar.perturb(["pick up the green cube", " "], SORT_TASK, 4)
    with pytest.raises(UnknownNameError, match="trajectory"):
        grammar.perturb(SORT_SEQ, SORT_TASK, 4, mode="trajectories")


def test_vocabulary_with_a_form_naming_two_categories_is_rejected(tmp_path):
    path = tmp_path / "grammar.json"
    path.write_text(
        json.dumps(
            {
                "colors": ["red"],
                "objects": {"cube": ["cube", "block"], "block": ["block"]},
                "relations": {"in": ["in"]},
                "actions": {"pick": ["pick up {obj}"]},
            }
        )
    )
    with pytest.raises(ConfigError, match="'block' names both"):
        GrammarPerturber(GrammarConfig(vocabulary=str(path)))


def test_factory():
    assert isinstance(make_perturber(SearchConfig()), GrammarPerturber)
    with pytest.raises(UnknownNameError, match=r"Did you mean 'grammar'"):
        SearchConfig(perturber="gramar")


def test_long_lines_parse_quickly_and_mismatched_gaps_are_left_alone(grammar):
    import time

    line = ", ".join(["put the green cube in the blue basket"] * 30)
    start = time.monotonic()
    assert len(grammar.grammar.parse(line).clauses) == 30
    assert not grammar.grammar.parse(line + ", wiggle").clauses
    assert time.monotonic() - start < 1.0
    # A gapped clause after a verb without a target ("pick up A and B in C") is not parsed, so no
    # rewrite can drop its target.
    assert not grammar.grammar.parse("pick up the green cube and the red cube in the basket").clauses


def test_pronouns_expand_and_contract_only_after_a_pick(grammar):
    short = "pick up the green cube and put it in the blue basket"
    out = [r[0] for r in grammar.perturb([short], short, 16, seed=0)]
    assert any(re.search(r"(put|place|set) the green (toy )?cube (in|into|inside) the blue", r) for r in out)
    long = "pick up the green cube, then put the green cube in the blue basket"
    out = [r[0] for r in grammar.perturb([long], long, 16, seed=0)]
    assert any(re.search(r"(put|place|set) it (in|into|inside) the blue", r) for r in out)
    # "it" after placing a mug in the microwave may mean the microwave: never expanded.
    mw = "put the white mug in the microwave and close it"
    for (r,) in grammar.perturb([mw], mw, 16, seed=0):
        assert re.search(r"(close|shut|push) it", r)


def test_a_small_rule_space_gives_fewer_rewrites_with_a_warning(grammar, caplog):
    out = grammar.perturb(["close the drawer"], "close the drawer", 16, seed=0)
    assert 1 <= len(out) < 16
    assert len(set(out)) == len(out)
    assert "found only" in caplog.text
