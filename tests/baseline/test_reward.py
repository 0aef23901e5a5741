"""The PPO reward against worked cases: scale, per-frame terms, calibration, non-finite states."""

from __future__ import annotations

import math

import torch

from supertrack.baseline.reward import calibrate_weights, reward, reward_scale, tracking_terms
from supertrack.learn.losses import POLICY_TERMS
from supertrack.state import BodyState


def two_bodies(lift: float = 0.0, n: int = 1) -> BodyState:
    """Root at the origin (identity), body 1 one metre above it (``lift`` higher); at rest. ``[n, 2]``."""
    pos = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0 + lift]]).expand(n, 2, 3).clone()
    rot = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(n, 2, 4).clone()
    return BodyState(pos, torch.zeros(n, 2, 3), rot, torch.zeros(n, 2, 3))


def test_reward_scale_is_the_papers():
    assert math.isclose(reward_scale(0.99), 1.0 / math.sqrt(5.0))
    assert math.isclose(reward_scale(0.9), 1.0 / math.sqrt(0.5))


def test_terms_of_a_perfect_frame_are_zero():
    terms = tracking_terms(two_bodies(), two_bodies())
    assert set(terms) == set(POLICY_TERMS)
    assert all(v.shape == (1,) and float(v) == 0.0 for v in terms.values())


def test_terms_of_a_raised_body():
    """Body 1 0.2 m too high: local position off by 0.2 in one of 2 x 3 components, height in one of 2."""
    terms = tracking_terms(two_bodies(0.2), two_bodies())
    assert math.isclose(float(terms["lpos"]), 0.2 / 6, rel_tol=1e-5)
    assert math.isclose(float(terms["hei"]), 0.2 / 2, rel_tol=1e-5)
    assert all(float(terms[k]) == 0.0 for k in ("lvel", "lrot", "lang", "up"))
    w = {k: 1.0 for k in POLICY_TERMS}
    expected = 0.5 * math.exp(-(0.2 / 6 + 0.1))
    assert math.isclose(float(reward(terms, w, 0.5)), expected, rel_tol=1e-5)


def test_terms_are_per_character():
    sim = two_bodies(0.0, n=3)
    sim.pos[1, 1, 2] += 0.3
    terms = tracking_terms(sim, two_bodies(0.0, n=3))
    assert terms["hei"].shape == (3,)
    assert torch.allclose(terms["hei"], torch.tensor([0.0, 0.15, 0.0]))


def test_calibrated_weights_give_each_term_a_sixth():
    terms = {k: torch.rand(50) * (i + 1) for i, k in enumerate(POLICY_TERMS)}
    w = calibrate_weights(terms)
    shares = [w[k] * float(terms[k].mean()) for k in POLICY_TERMS]
    assert all(math.isclose(s, 1 / 6, rel_tol=1e-6) for s in shares)
    assert math.isclose(float(reward({k: v.mean()[None] for k, v in terms.items()}, w, 1.0)), math.exp(-1),
                        rel_tol=1e-5)


def test_a_diverged_character_earns_nothing():
    sim = two_bodies(0.0, n=2)
    sim.pos[0] = float("nan")
    r = reward(tracking_terms(sim, two_bodies(0.0, n=2)), {k: 1.0 for k in POLICY_TERMS}, 1.0)
    assert float(r[0]) == 0.0 and float(r[1]) == 1.0
