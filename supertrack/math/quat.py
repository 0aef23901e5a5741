"""Quaternion maths, batched over any leading dimensions.

Every quaternion is ``[..., 4]`` in (w, x, y, z) order, like MuJoCo, and rotates vectors actively
(``v' = q v q^-1``). Composition ``quat_mul(a, b)`` applies ``b`` first, then ``a``.

Two exponential maps live here, and their names say which one:
- ``quat_exp(v)`` / ``quat_log(q)``: the quaternion exponential, ``exp(v) = (cos|v|, sin|v| v/|v|)``,
  so ``exp(v)`` rotates by ``2|v|`` radians about ``v``. The paper's ``exp(alpha/2 * o)`` is this.
- ``rotvec_to_quat(r)`` / ``quat_to_rotvec(q)``: rotation vectors (axis times angle).

All functions are pure and differentiable (torch), work on float32 and float64 and on any device.
"""

from __future__ import annotations

import torch
from torch import Tensor

_EPS = 1e-9


def quat_identity(shape: tuple[int, ...] = (), dtype=torch.float32, device=None) -> Tensor:
    """Identity quaternions. Shape: ``[*shape, 4]``."""
    q = torch.zeros(*shape, 4, dtype=dtype, device=device)
    q[..., 0] = 1.0
    return q


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a (x) b`` (rotate by b, then by a). ``[..., 4] x [..., 4] -> [..., 4]``."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    if av.dim() != bv.dim():
        av, bv = torch.broadcast_tensors(av, bv)
    v = aw * bv + bw * av + torch.linalg.cross(av, bv, dim=-1)
    return torch.cat((w, v), dim=-1)


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate, the inverse of a unit quaternion. ``[..., 4] -> [..., 4]``."""
    return torch.cat((q[..., :1], -q[..., 1:]), dim=-1)


def quat_normalize(q: Tensor) -> Tensor:
    """Scale to unit length. ``[..., 4] -> [..., 4]``."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def quat_canonical(q: Tensor) -> Tensor:
    """The same rotation with ``w >= 0``. ``[..., 4] -> [..., 4]``."""
    return torch.where(q[..., :1] < 0, -q, q)


def quat_rotate(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors ``v`` by unit quaternions ``q``. ``[..., 4], [..., 3] -> [..., 3]``."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_rotate_inv(q: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors by the inverse of ``q``. ``[..., 4], [..., 3] -> [..., 3]``."""
    return quat_rotate(quat_conj(q), v)


def quat_exp(v: Tensor) -> Tensor:
    """Quaternion exponential of pure-imaginary ``v``: a rotation by ``2|v|`` about ``v``.

    ``[..., 3] -> [..., 4]``. Smooth at ``v = 0`` (uses the sinc series there).
    """
    half = v.norm(dim=-1, keepdim=True)
    small = half < 1e-4
    safe = torch.where(small, torch.ones_like(half), half)
    sinc = torch.where(small, 1.0 - half * half / 6.0, torch.sin(safe) / safe)
    return torch.cat((torch.cos(half), sinc * v), dim=-1)


def quat_log(q: Tensor) -> Tensor:
    """Inverse of :func:`quat_exp` on the shortest arc: ``[..., 4] -> [..., 3]``, ``|log| <= pi/2``."""
    q = quat_canonical(q)
    u = q[..., 1:]
    s = u.norm(dim=-1, keepdim=True)
    half = torch.atan2(s, q[..., :1])
    small = s < 1e-4
    safe = torch.where(small, torch.ones_like(s), s)
    scale = torch.where(small, 1.0 + s * s / 6.0, half / safe)
    return scale * u


def rotvec_to_quat(r: Tensor) -> Tensor:
    """Rotation vector (axis times angle, radians) to quaternion. ``[..., 3] -> [..., 4]``."""
    return quat_exp(0.5 * r)


def quat_to_rotvec(q: Tensor) -> Tensor:
    """Quaternion to rotation vector on the shortest arc (angle <= pi). ``[..., 4] -> [..., 3]``."""
    return 2.0 * quat_log(q)


def quat_from_axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """Rotation by ``angle`` radians about unit ``axis``. ``[..., 3], [...] -> [..., 4]``."""
    half = 0.5 * angle.unsqueeze(-1)
    return torch.cat((torch.cos(half), torch.sin(half) * axis), dim=-1)


def quat_twist(q: Tensor, axis: Tensor) -> Tensor:
    """The twist of ``q`` about unit ``axis`` (swing-twist decomposition, ``q = swing (x) twist``): the
    rotation about ``axis`` nearest to ``q``, ``normalize(w, (v . axis) axis)``. Where ``q`` has no twist
    to speak of (a half turn about an axis perpendicular to ``axis``) it is the identity.
    ``[..., 4], [..., 3] -> [..., 4]``."""
    along = (q[..., 1:] * axis).sum(-1, keepdim=True)  # [..., 1]
    twist = torch.cat((q[..., :1], along * axis.expand_as(q[..., 1:])), dim=-1)
    norm = twist.norm(dim=-1, keepdim=True)
    identity = quat_identity(twist.shape[:-1], dtype=q.dtype, device=q.device)
    return torch.where(norm > 1e-6, twist / norm.clamp_min(1e-12), identity)


def quat_diff_rotvec(a: Tensor, b: Tensor) -> Tensor:
    """Rotation vector of ``a (x) b^-1``: the world-frame rotation taking ``b`` to ``a``.

    ``[..., 4], [..., 4] -> [..., 3]``. This is the paper's quaternion difference ``log(s (x) p^-1)``
    (times two, so that its length is the angle in radians).
    """
    return quat_to_rotvec(quat_mul(a, quat_conj(b)))


def quat_angle(a: Tensor, b: Tensor) -> Tensor:
    """Angle in radians between two rotations, in ``[0, pi]``. ``[..., 4] x2 -> [...]``."""
    dot = (a * b).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(dot)


def quat_slerp(a: Tensor, b: Tensor, t: Tensor) -> Tensor:
    """Spherical interpolation on the shortest arc; ``t`` in [0, 1]. ``[..., 4] x2, [...] -> [..., 4]``."""
    b = torch.where((a * b).sum(-1, keepdim=True) < 0, -b, b)
    delta = quat_log(quat_mul(quat_conj(a), b))  # [..., 3]
    return quat_normalize(quat_mul(a, quat_exp(delta * t.unsqueeze(-1))))


def quat_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices of unit quaternions. ``[..., 4] -> [..., 3, 3]``."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: Tensor) -> Tensor:
    """Rotation matrices to unit quaternions with ``w >= 0``. ``[..., 3, 3] -> [..., 4]``.

    Uses the largest of the four candidate denominators for numerical stability.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    cands = torch.stack(
        (
            torch.stack((1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01), -1),
            torch.stack((m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20), -1),
            torch.stack((m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21), -1),
            torch.stack((m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22), -1),
        ),
        dim=-2,
    )  # [..., 4, 4]; row k is 4*q_k*q scaled
    diag = torch.stack((cands[..., 0, 0], cands[..., 1, 1], cands[..., 2, 2], cands[..., 3, 3]), -1)
    best = diag.argmax(-1, keepdim=True)  # [..., 1]
    q = torch.gather(cands, -2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    return quat_canonical(quat_normalize(q))


def two_axis(q: Tensor) -> Tensor:
    """Two-axis rotation: the first two columns of the rotation matrix, ``[..., 4] -> [..., 6]``.

    Order: (column x, column y), i.e. ``[R00, R10, R20, R01, R11, R21]``.
    """
    m = quat_to_matrix(q)
    return torch.cat((m[..., :, 0], m[..., :, 1]), dim=-1)


def two_axis_to_quat(r6: Tensor) -> Tensor:
    """Inverse of :func:`two_axis` by Gram-Schmidt. ``[..., 6] -> [..., 4]``."""
    a = r6[..., :3]
    b = r6[..., 3:]
    x = a / a.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b = b - (x * b).sum(-1, keepdim=True) * x
    y = b / b.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    z = torch.linalg.cross(x, y, dim=-1)
    return matrix_to_quat(torch.stack((x, y, z), dim=-1))


def quat_from_euler(angles: Tensor, order: str) -> Tensor:
    """Intrinsic Euler angles to quaternions: ``R = R_o0(a0) R_o1(a1) R_o2(a2)``.

    ``angles``: ``[..., 3]`` radians; ``order``: three letters of 'xyz', e.g. ``'zyx'``.
    """
    if len(order) != 3 or any(c not in "xyz" for c in order.lower()):
        raise ValueError(f"Euler order must be three of 'xyz', got {order!r}")
    eye = torch.eye(3, dtype=angles.dtype, device=angles.device)
    q = None
    for k, c in enumerate(order.lower()):
        axis = eye["xyz".index(c)].expand(*angles.shape[:-1], 3)
        qk = quat_from_axis_angle(axis, angles[..., k])
        q = qk if q is None else quat_mul(q, qk)
    return q


def quat_unroll(q: Tensor, dim: int = 0) -> Tensor:
    """Flip signs along ``dim`` (time) so that neighbouring quaternions have a positive dot product.

    ``[..., 4] -> [..., 4]``; the rotations are unchanged.
    """
    q = q.movedim(dim, 0)
    if q.shape[0] < 2:
        return q.movedim(0, dim).clone()
    dots = (q[1:] * q[:-1]).sum(-1, keepdim=True)  # [T-1, ..., 1]
    step = torch.where(dots < 0, -1.0, 1.0).to(q.dtype)
    sign = torch.cat((torch.ones_like(step[:1]), torch.cumprod(step, dim=0)), dim=0)
    return (q * sign).movedim(0, dim)
