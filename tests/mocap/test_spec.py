"""Tests of the options after a data spec's ``#``."""

from __future__ import annotations

import pytest

from supertrack.errors import SupertrackError
from supertrack.mocap.spec import SpecOptions, split_spec, split_weighted


def test_a_spec_without_options_is_itself():
    assert split_spec("deepmimic:walk,run") == ("deepmimic:walk,run", SpecOptions())
    assert not SpecOptions().cut


def test_exclude_and_seconds_in_either_order():
    base, opts = split_spec("data/lafan1#seconds=5-#exclude=ground, obstacles")
    assert base == "data/lafan1"
    assert opts == SpecOptions(frozenset({"ground", "obstacles"}), 5.0, None) and opts.cut
    assert split_spec("a.bvh#exclude=X#seconds=-12.5")[1] == SpecOptions(frozenset({"x"}), 0.0, 12.5)
    assert split_spec("a.bvh#seconds=1.5-3")[1] == SpecOptions(frozenset(), 1.5, 3.0)
    assert split_spec("lafan1#weight=2.5#exclude=ground")[1] == SpecOptions(frozenset({"ground"}), weight=2.5)
    assert split_spec("lafan1#root-above=0.5#mirror")[1] == SpecOptions(mirror=True, root_above_m=0.5)
    assert split_spec("lafan1#tag=Loco, dance#exclude=x")[1] == SpecOptions(frozenset({"x"}),
                                                                           tags=frozenset({"loco", "dance"}))


def test_weighted_deepmimic_names_become_one_spec_each():
    """``deepmimic:walk*10,run,jump*0.5`` is walk at 10, run at 1, jump at 0.5, in that order, each with the
    list's options (a #weight= multiplies); a list without weights, or a file, stays one spec."""
    got = split_weighted("deepmimic:walk*10, run,jump*0.5#seconds=0-2#weight=2")
    assert got == [("deepmimic:walk", SpecOptions(frozenset(), 0.0, 2.0, 20.0)),
                   ("deepmimic:run", SpecOptions(frozenset(), 0.0, 2.0, 2.0)),
                   ("deepmimic:jump", SpecOptions(frozenset(), 0.0, 2.0, 1.0))]
    assert split_weighted("deepmimic:walk,run") == [("deepmimic:walk,run", SpecOptions())]
    assert split_weighted("takes/*.bvh#weight=3") == [("takes/*.bvh", SpecOptions(weight=3.0))]  # a glob's *


@pytest.mark.parametrize(("spec", "message"), [
    ("deepmimic:walk*", "'walk\\*' is not NAME or NAME\\*WEIGHT"),
    ("deepmimic:walk*0", "'walk\\*0' needs a weight above 0, not '0'"),
    ("deepmimic:walk*x,run", "'walk\\*x' needs a weight above 0"),
    ("deepmimic:walk*2*3", "is not NAME or NAME"),
    ("a.bvh#weight=-1", "'#weight=-1' needs a weight above 0"),
    ("a.bvh#weight=inf", "needs a weight above 0"),
])
def test_bad_weights_name_what_is_wrong(spec: str, message: str):
    with pytest.raises(SupertrackError, match=message):
        split_weighted(spec)


@pytest.mark.parametrize(("spec", "message"), [
    ("a.bvh#frames=1-2", "not an option; known: #exclude=..., #seconds=..., #weight=..., #tag=..."),
    ("a.bvh#tag=,", "#tag= names no tag"),
    ("a.bvh#exclude", "#exclude takes a value"),
    ("a.bvh#mirror#mirror", "#mirror is given twice"),
    ("a.bvh#exclude=", "names no tag"),
    ("a.bvh#seconds=3", "START-END in seconds"),
    ("a.bvh#seconds=a-b", "START-END in seconds"),
    ("a.bvh#seconds=3-1", "empty or negative"),
    ("a.bvh#exclude=x#exclude=y", "given twice"),
    ("a.bvh#root-above", "#root-above takes a value"),
    ("a.bvh#root-above=-0.5", "'#root-above=-0.5' needs a height in metres above 0"),
    ("a.bvh#root-above=half", "needs a height in metres above 0, not 'half'"),
])
def test_bad_options_name_what_is_wrong(spec: str, message: str):
    with pytest.raises(SupertrackError, match=message.replace(".", r"\.").replace("+", r"\+")):
        split_spec(spec)
