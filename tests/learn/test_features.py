"""Tests of the network inputs: Local(X) by hand, flat layout, target features, accelerations, normaliser."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import synthetic_clip

from supertrack.character.from_skeleton import build_from_skeleton
from supertrack.character.reference import build_reference
from supertrack.learn.features import (
    LocalFeatures,
    Normalizer,
    fit_stats,
    local,
    local_accelerations,
    local_next_velocities,
    target_features,
)
from supertrack.math.quat import quat_from_axis_angle, quat_mul, quat_rotate, two_axis
from supertrack.state import BodyState

C45 = math.cos(math.pi / 4)
YAW90 = torch.tensor([C45, 0.0, 0.0, C45])  # 90 degrees about +z: x -> y, y -> -x
ROLL90 = torch.tensor([C45, C45, 0.0, 0.0])  # 90 degrees about +x: y -> z, z -> -y


def two_body_state() -> BodyState:
    """Root at (1, 2, 0.5) yawed 90 degrees; body 1 at (1, 3, 0.7), rotated a further 90 degrees about the root's x."""
    pos = torch.tensor([[1.0, 2.0, 0.5], [1.0, 3.0, 0.7]])
    vel = torch.tensor([[0.5, 0.0, 0.0], [-2.0, 0.0, 0.0]])
    rot = torch.stack((YAW90, quat_mul(YAW90, ROLL90)))
    ang = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 3.0]])
    return BodyState(pos, vel, rot, ang)


def test_local_features_of_a_hand_worked_state():
    """With the root yawed 90 degrees (R^-1 maps world x -> -y, y -> x), Local(X) matches the values worked by hand."""
    f = local(two_body_state())
    # Positions relative to the root, in the root frame: (0, 1, 0.2) world -> (1, 0, 0.2).
    assert torch.allclose(f.pos_l, torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.2]]), atol=1e-6)
    # Velocities (0.5, 0, 0) -> (0, -0.5, 0) and (-2, 0, 0) -> (0, 2, 0).
    assert torch.allclose(f.vel_l, torch.tensor([[0.0, -0.5, 0.0], [0.0, 2.0, 0.0]]), atol=1e-6)
    # Angular velocities (1, 0, 0) -> (0, -1, 0); about z unchanged.
    assert torch.allclose(f.ang_l, torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, 3.0]]), atol=1e-6)
    # The root in its own frame is the identity; body 1 is R_x(90): columns x = (1, 0, 0), y = (0, 0, 1).
    assert torch.allclose(f.rot_l, torch.tensor([[1.0, 0, 0, 0, 1, 0], [1.0, 0, 0, 0, 0, 1]]), atol=1e-6)
    assert torch.allclose(f.height, torch.tensor([0.5, 0.7]))
    # A pure yaw leaves the up vector up.
    assert torch.allclose(f.up_l, torch.tensor([0.0, 0.0, 1.0]), atol=1e-6)


def test_up_vector_of_a_root_tilted_about_x():
    """A root rolled 90 degrees about x has its local +y pointing up, so the up vector in its frame is (0, 1, 0)."""
    x = BodyState(torch.zeros(1, 3), torch.zeros(1, 3), ROLL90[None], torch.zeros(1, 3))
    assert torch.allclose(local(x).up_l, torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)


def test_local_is_invariant_to_root_heading_and_horizontal_position():
    """Turning the whole character about z and sliding it along the ground leaves Local(X) unchanged."""
    x = two_body_state()
    turn = quat_from_axis_angle(torch.tensor([0.0, 0.0, 1.0]), torch.tensor(0.7)).expand(2, 4)
    moved = BodyState(quat_rotate(turn, x.pos) + torch.tensor([3.0, -1.0, 0.0]), quat_rotate(turn, x.vel),
                      quat_mul(turn, x.rot), quat_rotate(turn, x.ang))
    a, b = local(x), local(moved)
    for name in ("pos_l", "vel_l", "rot_l", "ang_l", "height", "up_l"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-5), name


def test_flat_layout_is_pos_vel_rot_ang_height_up():
    """flat() is [..., 16 B + 3]: pos (3B), vel (3B), rot (6B), ang (3B), height (B), up (3), in that order."""
    n, b = 5, 4
    f = LocalFeatures(
        pos_l=torch.full((n, b, 3), 1.0), vel_l=torch.full((n, b, 3), 2.0), rot_l=torch.full((n, b, 6), 3.0),
        ang_l=torch.full((n, b, 3), 4.0), height=torch.full((n, b), 5.0), up_l=torch.full((n, 3), 6.0),
    )
    flat = f.flat()
    assert flat.shape == (n, 16 * b + 3)
    sizes = [3 * b, 3 * b, 6 * b, 3 * b, b, 3]
    expected = torch.cat([torch.full((s,), float(k + 1)) for k, s in enumerate(sizes)])
    assert torch.equal(flat, expected.expand(n, -1))
    # Per-body blocks keep body-major order: body 1's position is entries 3..5.
    x = two_body_state()
    assert torch.allclose(local(x).flat()[3:6], torch.tensor([1.0, 0.0, 0.2]), atol=1e-6)


def test_target_features_are_two_axis_then_velocity():
    """target_features of J joints is [..., 9 J]: the two-axis rotations (6 J) then the velocities (3 J)."""
    n, j = 3, 5
    rot = quat_from_axis_angle(torch.tensor([0.0, 1.0, 0.0]).expand(n, j, 3), torch.rand(n, j))
    vel = torch.randn(n, j, 3)
    t = target_features(rot, vel)
    assert t.shape == (n, 9 * j)
    assert torch.allclose(t[:, : 6 * j], two_axis(rot).reshape(n, -1))
    assert torch.equal(t[:, 6 * j :], vel.reshape(n, -1))


def test_local_accelerations_of_constant_acceleration():
    """A state whose velocities change by dt a (and angular ones by dt alpha) gives a and alpha in the root frame."""
    dt = 1.0 / 60.0
    x = two_body_state()
    a = torch.tensor([[0.0, 1.0, 0.0], [2.0, 0.0, -9.81]])
    alpha = torch.tensor([[0.0, 0.0, 5.0], [1.0, 0.0, 0.0]])
    nxt = BodyState(x.pos + dt * x.vel, x.vel + dt * a, x.rot, x.ang + dt * alpha)
    out = local_accelerations(x, nxt, dt)
    assert out.shape == (12,)
    # Yaw 90: R^-1 (x, y, z) = (y, -x, z).
    acc = torch.tensor([[1.0, 0.0, 0.0], [0.0, -2.0, -9.81]])
    ang = torch.tensor([[0.0, 0.0, 5.0], [0.0, -1.0, 0.0]])
    assert torch.allclose(out, torch.cat((acc.flatten(), ang.flatten())), atol=1e-3)


def test_normalizer_round_trip_and_min_std():
    """Normalizer.fit gives zero-mean unit-std outputs, inverse undoes forward, a constant feature gets min_std."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2000, 3, generator=gen) * torch.tensor([2.0, 0.5, 0.0]) + torch.tensor([1.0, -3.0, 7.0])
    norm = Normalizer.fit(x, min_std=0.05)
    y = norm(x)
    assert torch.allclose(y.mean(0), torch.zeros(3), atol=1e-4)
    assert torch.allclose(y[:, :2].std(0), torch.ones(2), atol=1e-4)
    assert float(norm.std[2]) == pytest.approx(0.05)
    assert float(norm.mean[2]) == pytest.approx(7.0)
    assert torch.allclose(norm.inverse(y), x, atol=1e-5)
    # The statistics are buffers, so they travel with the state dict.
    assert set(norm.state_dict()) == {"mean", "std"}
    empty = Normalizer.empty(3)
    empty.load_state_dict(norm.state_dict())
    assert torch.allclose(empty(x), y)


def test_fit_stats_dimensions_on_the_synthetic_character():
    """fit_stats gives state [16 B + 3], target [9 J], accel [6 B] and (next-)velocity [6 B] normalisers, finite,
    stds clamped; the velocity one is the mean of the next frames' velocities in the root frame."""
    clip = synthetic_clip()
    character = build_from_skeleton(clip.skeleton, "syn", [clip])
    ref = build_reference([clip], character)
    b, j = character.num_bodies, character.num_joints
    stats = fit_stats(ref, character)
    for norm, dim, min_std in ((stats.state, 16 * b + 3, 0.05), (stats.target, 9 * j, 0.05),
                               (stats.accel, 6 * b, 0.5), (stats.vel, 6 * b, 0.05)):
        assert norm.mean.shape == (dim,) and norm.std.shape == (dim,)
        assert torch.isfinite(norm.mean).all() and torch.isfinite(norm.std).all()
        assert float(norm.std.min()) >= min_std - 1e-7
    k = ref.state
    want = local_next_velocities(k[torch.arange(ref.num_frames - 1)], k[torch.arange(1, ref.num_frames)]).mean(0)
    assert torch.allclose(stats.vel.mean, want, atol=1e-5)
    # The root's own local position never varies: mean 0, std clamped to the floor.
    assert torch.allclose(stats.state.mean[:3], torch.zeros(3), atol=1e-6)
    assert torch.allclose(stats.state.std[:3], torch.full((3,), 0.05))
