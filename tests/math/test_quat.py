"""Tests of the quaternion maths against cases worked out by hand (w-x-y-z, active rotations)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from supertrack.math.quat import (
    matrix_to_quat,
    quat_angle,
    quat_conj,
    quat_diff_rotvec,
    quat_exp,
    quat_from_axis_angle,
    quat_from_euler,
    quat_identity,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_rotate_inv,
    quat_slerp,
    quat_to_matrix,
    quat_to_rotvec,
    quat_twist,
    quat_unroll,
    rotvec_to_quat,
    two_axis,
    two_axis_to_quat,
)

D = torch.float64
H = math.sqrt(0.5)
QX90 = torch.tensor([H, H, 0.0, 0.0], dtype=D)  # +90 degrees about x
QY90 = torch.tensor([H, 0.0, H, 0.0], dtype=D)  # +90 degrees about y
QZ90 = torch.tensor([H, 0.0, 0.0, H], dtype=D)  # +90 degrees about z
EX, EY, EZ = torch.eye(3, dtype=D)


def random_quats(n: int, seed: int = 0) -> torch.Tensor:
    """``n`` random unit quaternions (float64)."""
    g = torch.Generator().manual_seed(seed)
    return quat_normalize(torch.randn(n, 4, generator=g, dtype=D))


def same_rotation(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-9) -> bool:
    """Whether ``a`` and ``b`` are the same rotations (``q`` and ``-q`` are one rotation)."""
    return bool(((a * b).sum(-1).abs() - 1.0).abs().max() < atol)


def rx(a: float) -> np.ndarray:
    """Rotation matrix about x by ``a`` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    """Rotation matrix about y by ``a`` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    """Rotation matrix about z by ``a`` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_identity_is_w_first():
    """The identity quaternion is (1, 0, 0, 0) in every batch entry."""
    q = quat_identity((2, 3), dtype=D)
    assert q.shape == (2, 3, 4)
    assert torch.equal(q, torch.tensor([1.0, 0, 0, 0], dtype=D).expand(2, 3, 4))


def test_mul_of_two_right_angles_matches_hand_product():
    """z90 (x) x90 = (1/2)(1, 1, 1, 1), worked out term by term (w = c^2, v = c^2 (x + z) + c^2 z x x)."""
    assert torch.allclose(quat_mul(QZ90, QX90), torch.tensor([0.5, 0.5, 0.5, 0.5], dtype=D))
    # The other order: x90 (x) z90 = (1/2)(1, 1, -1, 1): the cross term x x z = -y flips the y part.
    assert torch.allclose(quat_mul(QX90, QZ90), torch.tensor([0.5, 0.5, -0.5, 0.5], dtype=D))


def test_mul_applies_right_factor_first():
    """Rotating by quat_mul(a, b) equals rotating by b and then by a (x -> x by x90, then -> y by z90)."""
    q = quat_mul(QZ90, QX90)
    assert torch.allclose(quat_rotate(q, EX), EY)
    assert torch.allclose(quat_rotate(q, EY), EZ)  # y -> z by x90, z stays under z90
    assert torch.allclose(quat_rotate(q, EZ), EX)  # z -> -y by x90, -y -> x by z90
    v = torch.tensor([0.3, -1.2, 2.0], dtype=D)
    assert torch.allclose(quat_rotate(q, v), quat_rotate(QZ90, quat_rotate(QX90, v)))


def test_mul_broadcasts_over_batches():
    """quat_mul broadcasts a single quaternion against a batch."""
    qs = random_quats(5)
    out = quat_mul(QZ90, qs)
    assert out.shape == (5, 4)
    assert torch.allclose(out[3], quat_mul(QZ90, qs[3]))


def test_rotate_x_by_90_about_z_gives_y():
    """quat_rotate of the x axis by +90 degrees about z is the y axis; y goes to -x; z stays."""
    assert torch.allclose(quat_rotate(QZ90, EX), EY)
    assert torch.allclose(quat_rotate(QZ90, EY), -EX)
    assert torch.allclose(quat_rotate(QZ90, EZ), EZ)


def test_rotate_inv_and_conj_undo_rotation():
    """quat_rotate_inv undoes quat_rotate, and q (x) conj(q) is the identity."""
    qs = random_quats(8)
    v = torch.randn(8, 3, dtype=D, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(quat_rotate_inv(qs, quat_rotate(qs, v)), v)
    assert torch.allclose(quat_mul(qs, quat_conj(qs)), quat_identity((8,), dtype=D), atol=1e-12)
    assert torch.allclose(quat_rotate_inv(QZ90, EY), EX)


def test_exp_rotates_by_twice_the_length():
    """quat_exp((0, 0, pi/4)) is the 90-degree rotation about z: exp(v) rotates by 2|v| about v."""
    q = quat_exp(torch.tensor([0.0, 0.0, math.pi / 4], dtype=D))
    assert torch.allclose(q, QZ90)
    v = torch.tensor([0.2, -0.4, 0.1], dtype=D)
    q = quat_exp(v)
    assert torch.allclose(quat_angle(q, quat_identity(dtype=D)), 2 * v.norm())
    assert torch.allclose(quat_rotate(q, v), v)  # the axis is v itself


def test_log_is_inverse_of_exp():
    """quat_log(qz90) = (0, 0, pi/4) and log(exp(v)) = v for |v| <= pi/2, also at and near zero."""
    assert torch.allclose(quat_log(QZ90), torch.tensor([0.0, 0.0, math.pi / 4], dtype=D))
    g = torch.Generator().manual_seed(2)
    v = torch.randn(100, 3, dtype=D, generator=g)
    v = v / v.norm(dim=-1, keepdim=True) * torch.rand(100, 1, dtype=D, generator=g) * (math.pi / 2 - 1e-3)
    v[0] = 0.0
    v[1] = torch.tensor([1e-6, 0.0, -2e-6], dtype=D)
    assert torch.allclose(quat_log(quat_exp(v)), v, atol=1e-10)
    qs = random_quats(50)
    assert same_rotation(quat_exp(quat_log(qs)), qs)


def test_log_takes_the_shortest_arc():
    """quat_log of -q equals quat_log of q (the same rotation), so |log| never exceeds pi/2."""
    qs = random_quats(50)
    assert torch.allclose(quat_log(-qs), quat_log(qs))
    assert bool((quat_log(qs).norm(dim=-1) <= math.pi / 2 + 1e-12).all())


def test_exp_gradient_is_finite_and_exact_at_zero():
    """d quat_exp / dv at v = 0 is finite and equals [0; I] (w does not move, x-y-z move one for one)."""
    v = torch.zeros(3, dtype=D, requires_grad=True)
    jac = torch.autograd.functional.jacobian(quat_exp, v)
    assert torch.isfinite(jac).all()
    expected = torch.cat((torch.zeros(1, 3, dtype=D), torch.eye(3, dtype=D)))
    assert torch.allclose(jac, expected)
    w = torch.zeros(4, 3, requires_grad=True)
    quat_exp(w).sum().backward()
    assert torch.isfinite(w.grad).all()


def test_log_gradient_is_finite_at_identity():
    """d quat_log / dq at the identity is finite (the loss on rotation differences is smooth there)."""
    q = quat_identity((3,), dtype=D).requires_grad_(True)
    quat_log(q).sum().backward()
    assert torch.isfinite(q.grad).all()


def test_rotvec_conversions_match_axis_angle():
    """rotvec (0, 0, pi/2) is qz90; quat_to_rotvec inverts it; a 270-degree turn comes back as -90."""
    assert torch.allclose(rotvec_to_quat(torch.tensor([0.0, 0.0, math.pi / 2], dtype=D)), QZ90)
    assert torch.allclose(quat_to_rotvec(QX90), torch.tensor([math.pi / 2, 0.0, 0.0], dtype=D))
    q270 = quat_from_axis_angle(EY, torch.tensor(1.5 * math.pi, dtype=D))
    assert torch.allclose(quat_to_rotvec(q270), torch.tensor([0.0, -math.pi / 2, 0.0], dtype=D))
    r = torch.randn(20, 3, dtype=D, generator=torch.Generator().manual_seed(3))
    r = r / r.norm(dim=-1, keepdim=True) * 3.0  # 3 rad < pi
    assert torch.allclose(quat_to_rotvec(rotvec_to_quat(r)), r, atol=1e-9)


def test_axis_angle_and_diff_rotvec():
    """quat_from_axis_angle(z, pi/2) is qz90, and quat_diff_rotvec(qz90 (x) b, b) = (0, 0, pi/2)."""
    assert torch.allclose(quat_from_axis_angle(EZ, torch.tensor(math.pi / 2, dtype=D)), QZ90)
    b = random_quats(6)
    d = quat_diff_rotvec(quat_mul(QZ90, b), b)
    assert torch.allclose(d, torch.tensor([0.0, 0.0, math.pi / 2], dtype=D).expand(6, 3))


def test_twist_by_hand():
    """qz90 (x) qx90 is 120 degrees about (1, 1, 1), (1/2, 1/2, 1/2, 1/2): its twist about z is qz90. A rotation
    about z is its own twist, one about x has none (identity, also for the half turn, whose twist is undefined),
    and a per-row axis picks each row's own."""
    q = quat_mul(QZ90, QX90)
    assert torch.allclose(q, torch.full((4,), 0.5, dtype=D))
    assert torch.allclose(quat_twist(q, EZ), QZ90)
    about_z = quat_from_axis_angle(EZ, torch.tensor(0.7, dtype=D))
    assert torch.allclose(quat_twist(about_z, EZ), about_z)
    ident = quat_identity(dtype=D)
    assert torch.allclose(quat_twist(QX90, EZ), ident)
    assert torch.allclose(quat_twist(torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=D), EZ), ident)
    rows = quat_twist(q.expand(3, 4), torch.stack((EX, EY, EZ)))
    assert torch.allclose(rows, torch.stack((QX90, QY90, QZ90)))


def test_twist_leaves_a_swing_perpendicular_to_the_axis():
    """q = swing (x) twist, with the swing's axis perpendicular to the twist's: q (x) conj(twist) has no part
    along the axis, and the twist is a unit rotation about it."""
    q = random_quats(32, seed=3)
    axis = quat_rotate(random_quats(1, seed=4), EZ[None])[0]
    twist = quat_twist(q, axis)
    swing = quat_mul(q, quat_conj(twist))
    assert torch.allclose((swing[:, 1:] * axis).sum(-1), torch.zeros(32, dtype=D), atol=1e-12)
    assert torch.allclose(twist.norm(dim=-1), torch.ones(32, dtype=D))
    assert torch.allclose(torch.linalg.cross(twist[:, 1:], axis.expand(32, 3), dim=-1), torch.zeros(32, 3, dtype=D),
                          atol=1e-12)


def test_angle_between_rotations():
    """quat_angle(qz90, identity) = pi/2, and it ignores the sign of either quaternion."""
    ident = quat_identity(dtype=D)
    assert torch.allclose(quat_angle(QZ90, ident), torch.tensor(math.pi / 2, dtype=D))
    assert torch.allclose(quat_angle(-QZ90, ident), torch.tensor(math.pi / 2, dtype=D))
    assert torch.allclose(quat_angle(QX90, QZ90), torch.tensor(2 * math.pi / 3, dtype=D))  # 120 deg apart


def test_slerp_midpoint_is_half_rotation():
    """slerp(identity, qz90, 1/2) is 45 degrees about z; the ends are the inputs; it takes the shortest arc."""
    ident = quat_identity(dtype=D)
    half = torch.tensor(0.5, dtype=D)
    expected = torch.tensor([math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8)], dtype=D)
    assert torch.allclose(quat_slerp(ident, QZ90, half), expected)
    assert torch.allclose(quat_slerp(ident, -QZ90, half), expected)  # same rotation, shortest arc
    assert same_rotation(quat_slerp(QX90, QZ90, torch.tensor(0.0, dtype=D)), QX90)
    assert same_rotation(quat_slerp(QX90, QZ90, torch.tensor(1.0, dtype=D)), QZ90)
    mid = quat_slerp(QX90, QZ90, half)
    assert torch.allclose(quat_angle(mid, QX90), quat_angle(mid, QZ90))
    assert torch.allclose(quat_angle(mid, QX90), torch.tensor(math.pi / 3, dtype=D))


def test_matrix_of_qz90_by_hand():
    """quat_to_matrix(qz90) is [[0, -1, 0], [1, 0, 0], [0, 0, 1]], and matrix_to_quat returns qz90."""
    m = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=D)
    assert torch.allclose(quat_to_matrix(QZ90), m)
    assert torch.allclose(matrix_to_quat(m), QZ90)


def test_matrix_round_trip_with_w_nonnegative():
    """matrix_to_quat(quat_to_matrix(q)) is q up to sign, with w >= 0."""
    qs = random_quats(200)
    back = matrix_to_quat(quat_to_matrix(qs))
    assert bool((back[:, 0] >= 0).all())
    assert same_rotation(back, qs, atol=1e-12)
    assert torch.allclose(quat_to_matrix(back), quat_to_matrix(qs), atol=1e-12)


@pytest.mark.parametrize("angle", [math.pi, math.pi - 1e-7, math.pi - 1e-4, math.pi + 1e-7])
def test_matrix_round_trip_near_half_turn(angle: float):
    """Near and at 180 degrees (w close to 0) the matrix round trip stays exact about any axis."""
    axes = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [0.3, -0.8, 0.2]], dtype=D)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    q = quat_from_axis_angle(axes, torch.full((5,), angle, dtype=D))
    back = matrix_to_quat(quat_to_matrix(q))
    assert same_rotation(back, q, atol=1e-12)
    # diag(1, -1, -1) is the half turn about x: (0, 1, 0, 0) up to sign.
    half_x = matrix_to_quat(torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=D)))
    assert same_rotation(half_x, torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=D))


def test_two_axis_is_first_two_matrix_columns():
    """two_axis(qz90) = [0, 1, 0, -1, 0, 0]: column x then column y of its matrix."""
    assert torch.allclose(two_axis(QZ90), torch.tensor([0.0, 1.0, 0.0, -1.0, 0.0, 0.0], dtype=D))
    qs = random_quats(10)
    m = quat_to_matrix(qs)
    assert torch.allclose(two_axis(qs), torch.cat((m[..., :, 0], m[..., :, 1]), -1))


def test_two_axis_to_quat_inverts_two_axis():
    """two_axis_to_quat(two_axis(q)) is q, and a scaled, skewed pair is Gram-Schmidt-orthonormalised."""
    qs = random_quats(100)
    assert same_rotation(two_axis_to_quat(two_axis(qs)), qs, atol=1e-12)
    # x column scaled by 3, y column tilted towards x: still the 90-degree turn about z.
    skewed = torch.tensor([0.0, 3.0, 0.0, -1.0, 0.5, 0.0], dtype=D)
    assert same_rotation(two_axis_to_quat(skewed), QZ90)


def test_euler_xyz_is_product_of_axis_rotations():
    """quat_from_euler((a, b, c), 'xyz') = Rx(a) Ry(b) Rz(c), checked against hand-built matrices."""
    a, b, c = 0.3, -1.1, 2.0
    q = quat_from_euler(torch.tensor([a, b, c], dtype=D), "xyz")
    assert np.allclose(quat_to_matrix(q).numpy(), rx(a) @ ry(b) @ rz(c))
    q_zyx = quat_from_euler(torch.tensor([a, b, c], dtype=D), "zyx")
    assert np.allclose(quat_to_matrix(q_zyx).numpy(), rz(a) @ ry(b) @ rx(c))
    # A single axis: (0, 0, pi/2) in 'xyz' is qz90.
    assert torch.allclose(quat_from_euler(torch.tensor([0.0, 0.0, math.pi / 2], dtype=D), "xyz"), QZ90)


def test_euler_rejects_bad_order():
    """quat_from_euler raises ValueError for an order that is not three of x, y, z."""
    with pytest.raises(ValueError, match="Euler order"):
        quat_from_euler(torch.zeros(3), "xy")
    with pytest.raises(ValueError, match="Euler order"):
        quat_from_euler(torch.zeros(3), "xyw")


def test_unroll_makes_neighbours_agree_without_changing_rotations():
    """quat_unroll leaves every rotation as it was but makes each neighbouring dot product positive."""
    t = torch.linspace(0, 4 * math.pi, 50, dtype=D)
    q = quat_from_axis_angle(EZ.expand(50, 3), t)  # passes w = 0 twice: raw dots stay positive
    flip = torch.where(torch.rand(50, generator=torch.Generator().manual_seed(4)) < 0.5, -1.0, 1.0)
    noisy = (q * flip[:, None].to(D))[:, None, :].expand(50, 2, 4).clone()  # [T, 2, 4]
    noisy[:, 1] = -noisy[:, 1]
    out = quat_unroll(noisy, 0)
    assert out.shape == noisy.shape
    assert bool(((out[1:] * out[:-1]).sum(-1) > 0).all())
    assert same_rotation(out, noisy, atol=1e-12)
    assert torch.equal(out[0], noisy[0])  # the first frame keeps its sign
    # Along another dimension.
    out1 = quat_unroll(noisy.transpose(0, 1), 1)
    assert torch.allclose(out1, out.transpose(0, 1))


def test_float32_works():
    """The functions accept float32 and keep that dtype."""
    q = quat_exp(torch.tensor([0.1, 0.2, 0.3]))
    assert q.dtype == torch.float32
    assert two_axis(q).dtype == torch.float32
    assert matrix_to_quat(quat_to_matrix(q)).dtype == torch.float32


def test_unroll_sign_fixes_propagate():
    """A worked case: each flip carries on to the frames after it (the DeepMimic and BVH readers rely on it)."""
    q = torch.tensor([[1.0, 0, 0, 0], [-1.0, 0, 0, 0], [1.0, 0, 0, 0], [-0.9, 0.1, 0, 0]], dtype=torch.float64)
    fixed = quat_unroll(q, 0)
    assert fixed[:, 0].tolist() == pytest.approx([1.0, 1.0, 1.0, 0.9])
    assert fixed[3, 1] == pytest.approx(-0.1)
    one = q[1:2]
    assert torch.equal(quat_unroll(one, 0), one)  # a single frame stays (it came out empty before)
