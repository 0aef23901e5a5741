"""Inertialised transitions (Bollo 2016, in Holden's offset form): when the controller jumps to
another frame of the database, the jump's difference is kept as an offset on the new motion and
decays to nothing, critically damped, so the pose (and its velocity) stays continuous.

Rotations carry their offset as a rotation vector, ``exp(offset) (x) q``; positions as a vector.
"""

from __future__ import annotations

import math

from torch import Tensor

from supertrack.control.trajectory import damping
from supertrack.math.quat import quat_diff_rotvec, quat_mul, rotvec_to_quat


def decay(offset: Tensor, velocity: Tensor, halflife: float, dt: float) -> tuple[Tensor, Tensor]:
    """``(offset, velocity)`` ``dt`` seconds on of a critically damped spring towards 0 whose offset
    halves about every ``halflife`` seconds from rest (exact for any ``dt``)."""
    y = damping(halflife)
    j1 = velocity + offset * y
    e = math.exp(-y * dt)
    return e * (offset + j1 * dt), e * (velocity - j1 * y * dt)


def rotation_offset(src: Tensor, dst: Tensor) -> Tensor:
    """The rotation vector ``[..., 3]`` that takes ``dst`` to ``src`` (``[..., 4]`` each): with it,
    :func:`apply_rotation_offset` gives ``src`` back at the moment of the jump."""
    return quat_diff_rotvec(src, dst)


def apply_rotation_offset(offset: Tensor, q: Tensor) -> Tensor:
    """``exp(offset) (x) q``: ``[..., 3], [..., 4] -> [..., 4]``."""
    return quat_mul(rotvec_to_quat(offset), q)
