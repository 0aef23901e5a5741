"""PD targets from policy offsets (paper §3.3): ``t = exp(alpha/2 * o) (x) k_t``; or, with absolute
targets (§6's comparison), ``t = exp(alpha/2 * o)``: the policy gives the joint's rotation itself."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from supertrack.math.quat import quat_exp, quat_mul

ALPHA = math.radians(120.0)  # offset scale; METHOD.md §1: 120 degrees, not radians
TARGETS = ("offset", "absolute")  # what the policy's output is: an offset from the mocap, or the target


def mask_hinges(offsets: Tensor, hinge_axes: Tensor, hinge_mask: Tensor) -> Tensor:
    """Project the offsets of hinge joints onto their axis. ``[..., J, 3], [J, 3], [J] -> [..., J, 3]``."""
    along = (offsets * hinge_axes).sum(-1, keepdim=True) * hinge_axes
    return torch.where(hinge_mask[:, None], along, offsets)


def pd_targets(offsets: Tensor, kin_rot: Tensor, alpha: float = ALPHA, absolute: bool = False) -> Tensor:
    """Target joint rotations: offsets rotate the kinematic joint rotations by ``alpha * |o|``. With
    ``absolute`` the mocap's rotation is not used: the target is ``exp(alpha/2 o)`` itself, the
    rotation from the joint's rest pose (zero output: the rest pose).

    ``offsets [..., J, 3]`` (joint-local axis), ``kin_rot [..., J, 4]`` -> ``[..., J, 4]``.
    """
    turn = quat_exp(0.5 * alpha * offsets)
    return turn if absolute else quat_mul(turn, kin_rot)


def masked_pd_targets(offsets: Tensor, kin_rot: Tensor, hinge_axes: Tensor, hinge_mask: Tensor,
                      alpha: float = ALPHA, absolute: bool = False) -> Tensor:
    """The PD targets the character gets for ``offsets`` (the policy's, plus any exploration noise):
    hinge offsets masked to their axis first, then :func:`pd_targets`. The gym and the policy's
    imagined rollout both send these (``absolute``: see :func:`pd_targets`).
    ``[..., J, 3], [..., J, 4], [J, 3], [J] -> [..., J, 4]``."""
    return pd_targets(mask_hinges(offsets, hinge_axes, hinge_mask), kin_rot, alpha, absolute)
