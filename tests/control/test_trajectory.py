"""The player's desired trajectory: the critically damped spring is exact for any step, reaches the stick's
velocity, and the facing turns the short way round with its half-life."""

from __future__ import annotations

import math

import pytest
import torch

from supertrack.control.features import FUTURE
from supertrack.control.trajectory import GroundState, desired_trajectory, spring, stick_velocity


def still() -> GroundState:
    zero = torch.zeros(2, dtype=torch.float64)
    return GroundState(zero, zero, zero, torch.tensor(0.0, dtype=torch.float64))


def test_one_long_step_is_many_short_ones_and_the_velocity_is_reached():
    """From standing, asked for 1.5 m/s along +y: 60 steps of 1/60 s land where one step of 1 s does (the spring is
    exact); the position's rate is the velocity; after a few half-lives the velocity is the desired one and the
    acceleration gone."""
    goal = torch.tensor([0.0, 1.5], dtype=torch.float64)
    face = torch.tensor(math.pi / 2, dtype=torch.float64)
    many = still()
    for _ in range(60):
        many = spring(many, goal, face, 0.3, 1 / 60)
    one = spring(still(), goal, face, 0.3, 1.0)
    for a, b in ((many.pos, one.pos), (many.vel, one.vel), (many.acc, one.acc), (many.facing, one.facing)):
        assert torch.allclose(a, b, atol=1e-9)
    a, b = spring(still(), goal, face, 0.3, 0.5), spring(still(), goal, face, 0.3, 0.5 + 1e-6)
    assert torch.allclose((b.pos - a.pos) / 1e-6, a.vel, atol=1e-4)
    late = spring(still(), goal, face, 0.3, 5.0)
    assert torch.allclose(late.vel, goal, atol=1e-4) and late.acc.abs().max() < 1e-3 and late.pos[1] > 6.0


def test_the_facing_halves_its_gap_each_half_life_the_short_way_round():
    zero = torch.zeros(2, dtype=torch.float64)
    start = GroundState(zero, zero, zero, torch.tensor(math.radians(170), dtype=torch.float64))
    goal = torch.tensor(math.radians(-170), dtype=torch.float64)  # 20 degrees on through +-180, not 340 back
    half = spring(start, torch.zeros(2, dtype=torch.float64), goal, 0.3, 0.3, facing_halflife=0.3)
    assert math.degrees(float(half.facing)) == pytest.approx(180.0, abs=1e-6)


def test_the_trajectory_samples_are_the_spring_20_40_and_60_frames_on():
    """Already at the desired velocity with no acceleration, the samples lie on a straight line at that speed; the
    facing samples are unit vectors; standing and asked for nothing, they stay put."""
    v = torch.tensor([1.0, 0.0], dtype=torch.float64)
    moving = GroundState(torch.tensor([2.0, 3.0], dtype=torch.float64), v, torch.zeros(2, dtype=torch.float64),
                         torch.tensor(0.0, dtype=torch.float64))
    pos, facing = desired_trajectory(moving, v, torch.tensor(0.0, dtype=torch.float64), fps=60.0)
    expected = torch.tensor([[2.0 + k / 60, 3.0] for k in FUTURE], dtype=torch.float64)
    assert torch.allclose(pos, expected, atol=1e-9)
    assert torch.allclose(facing, torch.tensor([1.0, 0.0], dtype=torch.float64).expand(3, 2))
    pos, _ = desired_trajectory(still(), torch.zeros(2, dtype=torch.float64), torch.tensor(0.0, dtype=torch.float64),
                                fps=60.0)
    assert pos.abs().max() == 0.0


def test_the_stick_gives_a_velocity_up_to_full_speed():
    assert torch.allclose(stick_velocity(torch.tensor([3.0, 4.0]), 2.0), torch.tensor([1.2, 1.6]))
    assert torch.allclose(stick_velocity(torch.tensor([0.3, 0.0]), 2.0), torch.tensor([0.6, 0.0]))
    assert stick_velocity(torch.zeros(2), 2.0).abs().max() == 0.0
