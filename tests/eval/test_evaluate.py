"""Tests of the evaluation: survival keys within the horizon, bounded figures, determinism per seed, falls."""

from __future__ import annotations

import math

import pytest
import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.eval.evaluate import EPISODE_FRAMES, EvalConfig, evaluate, fall_moments, falls_line, where_fell
from supertrack.learn.features import fit_stats
from supertrack.learn.networks import NetConfig, Policy
from supertrack.sim.step import GymConfig, zero_policy
from supertrack.state import BodyState


def huge_offsets(sim: BodyState, kin_next: BodyState) -> torch.Tensor:
    """Offsets of 2 on every axis of every joint (about 400 degrees of target rotation): the character collapses."""
    return torch.full((sim.pos.shape[0], sim.pos.shape[1] - 1, 3), 2.0)


def run(character: Character, reference: Reference, policy=zero_policy, seconds: float = 2.0, seed: int = 0) -> dict:
    """evaluate() with 4 episodes."""
    return evaluate(character, reference, policy, GymConfig(), EvalConfig(episodes=4, max_seconds=seconds, seed=seed))


def test_zero_policy_figures_are_well_formed(character: Character, reference: Reference):
    """With max_seconds 2 no survival time (5, 10, 30, 60 s) is reported; the episode length is in [0, 1], the
    errors are finite and non-negative and the curve starts alive."""
    r = run(character, reference)
    assert r["survival"] == {} and r["episodes"] == 4 and r["max_seconds"] == 2.0
    assert 0.0 <= r["normalized_episode_length"] <= 1.0
    assert r["normalized_episode_length"] <= 2.0 * 60 / EPISODE_FRAMES + 1e-9
    for key in ("pos_err_w_m", "pos_err_l_m", "rot_err_rad", "mean_survival_s"):
        assert math.isfinite(r[key]) and r[key] >= 0.0, key
    curve = r["survival_curve"]
    assert len(curve) == round(2.0 / r["survival_curve_dt_s"]) and curve[0] == 1.0
    assert all(0.0 <= c <= 1.0 for c in curve) and all(a >= b for a, b in zip(curve, curve[1:], strict=False))


def test_survival_keys_are_those_within_max_seconds(character: Character, reference: Reference):
    """max_seconds 10.5 reports S(5 s) and S(10 s) only."""
    r = run(character, reference, huge_offsets, seconds=10.5)
    assert list(r["survival"]) == ["5s", "10s"]


def test_same_seed_gives_identical_results(character: Character, reference: Reference):
    """Two evaluations with the same seed return identical dicts; another seed starts elsewhere."""
    a, b = run(character, reference, seed=3), run(character, reference, seed=3)
    assert a == b
    c = run(character, reference, seed=4)
    assert set(c) == set(a) and c["seed"] == 4
    assert c != {**a, "seed": 4}


def test_a_collapsing_policy_survives_nothing(character: Character, reference: Reference):
    """A policy of huge offsets makes every character fall as soon as falls count (48 frames): S(5 s) = 0 and
    the normalised episode length is about 48 / 512."""
    r = run(character, reference, huge_offsets, seconds=6.0)
    assert r["survival"] == {"5s": 0.0}
    assert r["normalized_episode_length"] < 0.15
    assert r["mean_survival_s"] < 1.5
    assert r["survival_curve"][-1] == 0.0


def test_falls_say_where_in_the_clip_each_episode_ended(character: Character, reference: Reference):
    """A collapsing policy: every episode ends once falls count (48 frames), so there is one fall per episode,
    named by its clip, at a second inside the clip (2 s long), in time order."""
    r = run(character, reference, huge_offsets, seconds=6.0)
    falls = r["falls"]
    assert len(falls) == r["episodes"] == 4
    assert all(f["clip"] == "synthetic" and 0.0 <= f["t_s"] < 120 / 60 for f in falls)
    assert [f["t_s"] for f in falls] == sorted(f["t_s"] for f in falls)
    assert all(set(f) == {"clip", "t_s", "why", "off_m", "off_deg"} and f["why"] == "fell" for f in falls)
    assert r["ends"] == {"fell": 4, "strayed": 0, "turned": 0, "diverged": 0}


def test_an_episode_that_drifts_ends_as_strayed_or_turned(character: Character, reference: Reference):
    """With the drift counted (gym.drift_on_flat) and no fall possible (gym.fall_height 100 m), the zero policy's
    characters end once the drift counts (48 frames): as strayed with gym.drift_m of 1 mm, as turned with
    gym.drift_rad of 1e-6 rad and the place's bound out of reach. (Which cause wins when several hold:
    test_terrain_learning's worked case of failure_cause.)"""
    run = EvalConfig(episodes=4, max_seconds=2.0)
    for why, bounds in (("strayed", {"drift_m": 1e-3}), ("turned", {"drift_m": 1e3, "drift_rad": 1e-6})):
        cfg = GymConfig(drift_on_flat=True, fall_height=100.0, **bounds)
        ended = evaluate(character, reference, zero_policy, cfg, run)
        assert ended["ends"] == {"fell": 0, "strayed": 0, "turned": 0, "diverged": 0} | {why: 4}
        assert [f["why"] for f in ended["falls"]] == [why] * 4
        if why == "strayed":  # the root's offset as it ended: past the 1 mm it crossed
            assert all(f["off_m"] >= 1e-3 for f in ended["falls"])


def test_where_fell_names_the_clip_and_second_a_cyclic_clip_within_its_loop(character: Character):
    """Worked case: a once clip of 120 frames and a cyclic one of 90 (a loop of 89: its last frame, equal to its
    first, is dropped); frame 30 of the first is 0.5 s, frame 200 of the cyclic one is frame 22 of its loop
    (200 - 2 x 89), and a frame past a once clip's end is its last."""
    from conftest import synthetic_clip

    from supertrack.character.reference import build_reference

    ref = build_reference([synthetic_clip(120), synthetic_clip(90, cyclic=True)], character)
    ref.names = ["once", "loop"]
    off = torch.tensor([[float("nan"), float("nan")], [0.3, math.pi / 4], [1.234, math.pi / 2]])
    got = where_fell(ref, torch.tensor([1, 0, 0]), torch.tensor([200, 30, 500]), torch.tensor([4, 1, 3]), off)
    assert got == [{"clip": "once", "t_s": 0.5, "why": "fell", "off_m": 0.3, "off_deg": 45},
                   {"clip": "once", "t_s": round(119 / 60, 2), "why": "turned", "off_m": 1.234, "off_deg": 90},
                   {"clip": "loop", "t_s": round(22 / 60, 2), "why": "diverged", "off_m": None, "off_deg": None}]
    none = torch.zeros(0, dtype=torch.long)
    assert where_fell(ref, none, none, none, torch.zeros(0, 2)) == []


def test_fall_moments_count_the_falls_in_stretches_of_each_clip_most_first():
    """Worked case, 5-s stretches: a at 1, 2 and 4 s (three in 0-5 s) and 12 s; b at 3 and 4.9 s and 5.0 s."""
    falls = ([{"clip": "a", "t_s": t, "why": "fell"} for t in (1.0, 2.0, 4.0, 12.0)]
             + [{"clip": "b", "t_s": t, "why": w} for t, w in ((3.0, "fell"), (4.9, "strayed"), (5.0, "fell"))])
    assert fall_moments(falls) == [
        {"clip": "a", "from_s": 0.0, "to_s": 5.0, "falls": 3},
        {"clip": "b", "from_s": 0.0, "to_s": 5.0, "falls": 2},
        {"clip": "a", "from_s": 10.0, "to_s": 15.0, "falls": 1},
        {"clip": "b", "from_s": 5.0, "to_s": 10.0, "falls": 1},
    ]
    assert fall_moments(falls, bin_s=10.0)[0] == {"clip": "a", "from_s": 0.0, "to_s": 10.0, "falls": 3}
    assert fall_moments([]) == []
    with pytest.raises(ValueError, match="bin_s"):
        fall_moments(falls, bin_s=0.0)
    assert falls_line(falls, 10, top=2) == ("7 of 10 episodes ended (fell 6, strayed 1); most at a 0-5 s: 3, "
                                            "b 0-5 s: 2; 2 elsewhere")
    assert falls_line([], 10) == "no episode of 10 ended"
    assert falls_line(falls[:4], 4, named=False) == "4 of 4 episodes ended (fell 4); most at 0-5 s: 3, 10-15 s: 1"
    assert falls_line(falls[:4], 4).startswith("4 of 4 episodes ended (fell 4); most at a 0-5 s: 3")  # several clips


def test_a_network_policy_can_be_evaluated(character: Character, reference: Reference):
    """A Policy module (as a trained run holds) evaluates without gradients and gives the same keys."""
    torch.manual_seed(0)
    stats = fit_stats(reference, character)
    pol = Policy(character.num_bodies, character.num_joints, NetConfig(1, 16), stats.state,
                 character.hinge_axes[1:], character.hinge_mask).eval()
    r = run(character, reference, pol, seconds=1.0)
    assert set(r) == set(run(character, reference, seconds=1.0))
    assert 0.0 <= r["normalized_episode_length"] <= 1.0


def test_per_clip_is_each_clip_alone_and_a_weighted_overall(character: Character):
    """evaluate_per_clip: one entry per clip, equal to evaluate() on that clip alone; ``overall`` is each
    figure weighted by the clips' sampling weights (3:1 here)."""
    from conftest import synthetic_clip

    from supertrack.character.reference import build_reference
    from supertrack.eval.evaluate import evaluate_per_clip

    ref = build_reference([synthetic_clip(120), synthetic_clip(90)], character, [3.0, 1.0])
    cfg = EvalConfig(episodes=3, max_seconds=6.0, seed=1)
    res = evaluate_per_clip(character, ref, huge_offsets, GymConfig(), cfg)
    assert [r["clip"] for r in res["per_clip"]] == ref.names and res["episodes_per_clip"] == 3
    for c, r in enumerate(res["per_clip"]):
        alone = evaluate(character, ref.only(c), huge_offsets, GymConfig(), cfg)
        assert {k: v for k, v in r.items() if k not in ("clip", "weight")} == alone
    a, b = res["per_clip"]
    for key in ("normalized_episode_length", "rot_err_rad", "pos_err_l_m"):
        assert res["overall"][key] == pytest.approx(0.75 * a[key] + 0.25 * b[key], abs=1e-4)
    assert res["overall"]["survival"] == {"5s": 0.0}


def test_per_tag_averages_the_clips_of_each_shared_tag():
    """per_tag: a tag of two of three clips is their weighted mean (weights 3 and 1); a tag of one clip (its row)
    or of all three (overall) is left out; tags that do not match the clips are an error."""
    from supertrack.eval.evaluate import PER_CLIP_MEANS, per_tag

    def row(name: str, weight: float, value: float) -> dict:
        return {"clip": name, "weight": weight, **{k: value for k in PER_CLIP_MEANS},
                "survival": {"10s": value, "60s": value / 2}}

    rows = [row("walk1_subject1", 3.0, 1.0), row("walk3_subject2", 1.0, 0.6), row("dance1_subject1", 2.0, 0.2)]
    tags = [{"lafan1", "walk", "subject1"}, {"lafan1", "walk", "subject2"}, {"lafan1", "dance", "subject1"}]
    got = per_tag(rows, tags)
    assert list(got) == ["subject1", "walk"]
    assert got["walk"]["clips"] == 2
    assert got["walk"]["normalized_episode_length"] == pytest.approx(0.75 * 1.0 + 0.25 * 0.6)
    assert got["walk"]["survival"] == {"10s": pytest.approx(0.9), "60s": pytest.approx(0.45)}
    assert got["subject1"]["rot_err_rad"] == pytest.approx(0.6 * 1.0 + 0.4 * 0.2)
    with pytest.raises(ValueError, match="2 clips' tags for 3 clips"):
        per_tag(rows, tags[:2])
