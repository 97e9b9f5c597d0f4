"""The perturber seam's helpers: run-length segments and distinct, clean rewrites."""

from __future__ import annotations

from vlasteer.perturber import distinct_rewrites
from vlasteer.perturber import expand
from vlasteer.perturber import is_clean
from vlasteer.perturber import segments


def test_segments_round_trip():
    seq = ["a", "a", "b", "a", "a", "a"]
    phrases, runs = segments(seq)
    assert phrases == ["a", "b", "a"]
    assert runs == [2, 1, 3]
    assert expand(phrases, runs) == tuple(seq)
    assert expand(["x", "y", "z"], runs) == ("x", "x", "y", "z", "z", "z")


def test_distinct_rewrites_ignores_case_spacing_and_full_stops():
    seed = ("Pick up the cube.",)
    candidates = [("pick up  the cube",), ("grab the cube",), ("Grab the cube.",), ("lift the cube",)]
    assert distinct_rewrites(seed, candidates, 5) == [("grab the cube",), ("lift the cube",)]
    assert distinct_rewrites(seed, candidates, 1) == [("grab the cube",)]


def test_is_clean():
    assert is_clean("put the cube in the bin")
    assert not is_clean("")
    assert not is_clean("two\nlines")
    assert not is_clean(3)
    assert not is_clean("x" * 301)
