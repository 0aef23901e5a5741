"""Tests of PD targets from policy offsets, t = exp(alpha/2 * o) (x) k, and of hinge masking."""

from __future__ import annotations

import math

import torch

from supertrack.math.quat import quat_angle, quat_conj, quat_mul, quat_normalize, quat_rotate
from supertrack.math.targets import ALPHA, mask_hinges, pd_targets

D = torch.float64
H = math.sqrt(0.5)
QX90 = torch.tensor([H, H, 0.0, 0.0], dtype=D)
QZ90 = torch.tensor([H, 0.0, 0.0, H], dtype=D)


def test_alpha_is_120_degrees():
    """ALPHA is 120 degrees in radians (METHOD.md §1), not 120 radians."""
    assert math.isclose(ALPHA, 2 * math.pi / 3)


def test_zero_offsets_give_kinematic_rotations():
    """pd_targets with zero offsets returns kin_rot unchanged, for every batch shape."""
    g = torch.Generator().manual_seed(0)
    kin = quat_normalize(torch.randn(5, 7, 4, generator=g))
    assert torch.allclose(pd_targets(torch.zeros(5, 7, 3), kin), kin)


def test_offset_rotates_by_alpha_times_length_about_itself():
    """o = (0, 0, 1) * (pi/2) / alpha on k = identity gives qz90; on k = qx90 it gives qz90 (x) qx90."""
    o = torch.tensor([[0.0, 0.0, (math.pi / 2) / ALPHA]], dtype=D)  # [J=1, 3]
    ident = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=D)
    assert torch.allclose(pd_targets(o, ident), QZ90[None])
    t = pd_targets(o, QX90[None])
    assert torch.allclose(t, torch.tensor([[0.5, 0.5, 0.5, 0.5]], dtype=D))  # z90 (x) x90 by hand
    # The offset rotation is applied after k: x -> (x90) x -> (z90) y.
    x_axis = torch.tensor([[1.0, 0.0, 0.0]], dtype=D)
    assert torch.allclose(quat_rotate(t, x_axis), torch.tensor([[0.0, 1.0, 0.0]], dtype=D))


def test_offset_angle_scales_with_alpha():
    """The angle between target and kinematic rotation is alpha * |o| (here with a custom alpha)."""
    g = torch.Generator().manual_seed(1)
    kin = quat_normalize(torch.randn(10, 4, generator=g, dtype=D))
    o = torch.randn(10, 3, generator=g, dtype=D) * 0.3
    for alpha in (ALPHA, 1.0):
        t = pd_targets(o, kin, alpha)
        assert torch.allclose(quat_angle(t, kin), alpha * o.norm(dim=-1), atol=1e-9)
        axis = quat_mul(t, quat_conj(kin))[..., 1:]  # vector part of t (x) k^-1
        assert torch.allclose(torch.linalg.cross(axis, o, dim=-1), torch.zeros(10, 3, dtype=D), atol=1e-9)


def test_mask_hinges_projects_onto_axis_and_keeps_ball_joints():
    """A hinge joint keeps only its offset component along its axis; ball joints keep all three."""
    axes = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    mask = torch.tensor([True, False, True])
    o = torch.tensor([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]],
                      [[-1.0, 0.5, 0.0], [0.0, 0.0, 0.0], [0.1, 0.2, -0.3]]])  # [N=2, J=3, 3]
    out = mask_hinges(o, axes, mask)
    expected = torch.tensor([[[0.0, 2.0, 0.0], [4.0, 5.0, 6.0], [0.0, 0.0, 9.0]],
                             [[0.0, 0.5, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -0.3]]])
    assert torch.allclose(out, expected)


def test_mask_hinges_oblique_axis():
    """With a unit axis (1, 1, 0)/sqrt(2), offset (1, 0, 5) becomes (1/2, 1/2, 0)."""
    axes = torch.tensor([[H, H, 0.0]], dtype=D)
    out = mask_hinges(torch.tensor([[1.0, 0.0, 5.0]], dtype=D), axes, torch.tensor([True]))
    assert torch.allclose(out, torch.tensor([[0.5, 0.5, 0.0]], dtype=D))


def test_mask_hinges_without_hinges_is_identity():
    """With no hinge in the mask the offsets come back untouched."""
    o = torch.randn(4, 3, 3)
    assert torch.equal(mask_hinges(o, torch.eye(3), torch.zeros(3, dtype=torch.bool)), o)


def test_absolute_targets_ignore_the_mocap():
    """gym.targets=absolute: t = exp(alpha/2 o), whatever k is: zero output is the rest pose (identity), and
    o = (0, 0, 1) (pi/2) / alpha is qz90 on any k; masked_pd_targets masks the hinges first, as for offsets."""
    from supertrack.math.targets import masked_pd_targets

    g = torch.Generator().manual_seed(2)
    kin = quat_normalize(torch.randn(4, 3, 4, generator=g, dtype=D))
    ident = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=D).expand(4, 3, 4)
    assert torch.allclose(pd_targets(torch.zeros(4, 3, 3, dtype=D), kin, absolute=True), ident)
    o = torch.zeros(4, 3, 3, dtype=D)
    o[..., 2] = (math.pi / 2) / ALPHA
    assert torch.allclose(pd_targets(o, kin, absolute=True), QZ90.expand(4, 3, 4))
    axes = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], dtype=D)
    mask = torch.tensor([True, True, False])
    t = masked_pd_targets(o, kin, axes, mask, absolute=True)  # joint 0's hinge (x) drops the z offset
    assert torch.allclose(t[:, 0], ident[:, 0]) and torch.allclose(t[:, 1:], QZ90.expand(4, 2, 4))
