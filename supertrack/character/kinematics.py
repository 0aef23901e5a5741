"""Between MuJoCo's joint coordinates and world body states, batched and without MuJoCo.

MuJoCo conventions used (checked against MuJoCo in the tests): a free joint's ``qpos`` is world
position then rotation, its ``qvel`` the world linear velocity then the angular velocity in the
body frame; a ball joint's ``qpos`` is its rotation relative to the body's rest frame and its
``qvel`` the angular velocity in the child body frame; a hinge rotates about its axis in the body
frame. Joints sit at body origins.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from supertrack.character.character import Character
from supertrack.math.quat import (
    quat_conj,
    quat_from_axis_angle,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_rotate_inv,
    quat_to_rotvec,
)
from supertrack.state import BodyState


@dataclass
class JointLayout:
    """Where each body's joint lives in ``qpos`` / ``qvel``: ``qpos_adr [B]``, ``qvel_adr [B]``."""

    qpos_adr: list[int]
    qvel_adr: list[int]
    nq: int
    nv: int

    @staticmethod
    def of(character: Character) -> JointLayout:
        sizes = {"free": (7, 6), "ball": (4, 3), "hinge": (1, 1)}
        qa, va, nq, nv = [], [], 0, 0
        for d in character.joint_dofs:
            qa.append(nq)
            va.append(nv)
            nq += sizes[d][0]
            nv += sizes[d][1]
        return JointLayout(qa, va, nq, nv)


def _groups(character: Character) -> tuple[Tensor, Tensor]:
    """Body indices with ball joints and with hinges."""
    dofs = character.joint_dofs
    ball = torch.tensor([b for b in range(1, len(dofs)) if dofs[b] == "ball"], dtype=torch.long)
    hinge = torch.tensor([b for b in range(1, len(dofs)) if dofs[b] == "hinge"], dtype=torch.long)
    return ball, hinge


def _levels(character: Character) -> list[Tensor]:
    """Non-root bodies grouped by depth in the tree: ``[depth 1 bodies, depth 2 bodies, ...]``."""
    depth = [0] * character.num_bodies
    for b in range(1, character.num_bodies):
        depth[b] = depth[character.body_parents[b]] + 1
    return [torch.tensor([b for b in range(character.num_bodies) if depth[b] == d])
            for d in range(1, max(depth) + 1)]


def body_states(character: Character, qpos: Tensor, qvel: Tensor) -> BodyState:
    """World body states from joint coordinates. ``qpos [N, nq]``, ``qvel [N, nv]`` -> ``[N, B]``.

    Works level by level down the tree (all bodies of one depth at once), so the number of tensor
    operations grows with the tree's depth, not with its number of bodies.
    """
    lay = JointLayout.of(character)
    n, nb, dtype = qpos.shape[0], character.num_bodies, qpos.dtype
    parents = torch.tensor(character.body_parents)
    body_pos = character.body_pos.to(dtype)
    body_quat = character.body_quat.to(dtype)
    axes = character.hinge_axes.to(dtype)
    local = torch.zeros(n, nb, 4, dtype=dtype)  # joint rotation of each body, [N, B, 4]
    local_w = torch.zeros(n, nb, 3, dtype=dtype)  # joint angular velocity, child frame, [N, B, 3]
    ball, hinge = _groups(character)
    if ball.numel():
        qa = torch.tensor(lay.qpos_adr)[ball]
        va = torch.tensor(lay.qvel_adr)[ball]
        local[:, ball] = qpos[:, qa[:, None] + torch.arange(4)]
        local_w[:, ball] = qvel[:, va[:, None] + torch.arange(3)]
    if hinge.numel():
        qa = torch.tensor(lay.qpos_adr)[hinge]
        va = torch.tensor(lay.qvel_adr)[hinge]
        local[:, hinge] = quat_from_axis_angle(axes[hinge], qpos[:, qa])
        local_w[:, hinge] = axes[hinge] * qvel[:, va, None]
    pos = torch.empty(n, nb, 3, dtype=dtype)
    rot = torch.empty(n, nb, 4, dtype=dtype)
    vel = torch.empty(n, nb, 3, dtype=dtype)
    ang = torch.empty(n, nb, 3, dtype=dtype)
    pos[:, 0] = qpos[:, 0:3]
    rot[:, 0] = quat_normalize(qpos[:, 3:7])
    vel[:, 0] = qvel[:, 0:3]
    ang[:, 0] = quat_rotate(rot[:, 0], qvel[:, 3:6])
    for bodies in _levels(character):
        p = parents[bodies]
        rp, xp, wp = rot[:, p], pos[:, p], ang[:, p]
        r = quat_mul(quat_mul(rp, body_quat[bodies]), local[:, bodies])
        x = xp + quat_rotate(rp, body_pos[bodies].expand(n, -1, -1))
        rot[:, bodies] = r
        pos[:, bodies] = x
        ang[:, bodies] = wp + quat_rotate(r, local_w[:, bodies])
        vel[:, bodies] = vel[:, p] + torch.linalg.cross(wp, x - xp, dim=-1)
    return BodyState(pos, vel, rot, ang)


def joint_coordinates(
    character: Character, root: BodyState, joint_rot: Tensor, joint_vel: Tensor
) -> tuple[Tensor, Tensor]:
    """``qpos [N, nq]``, ``qvel [N, nv]`` that put the character in a reference pose.

    ``root``: the root body's state ``[N]`` (fields ``[N, 3]`` / ``[N, 4]``); ``joint_rot [N, J, 4]``
    and ``joint_vel [N, J, 3]`` as in :class:`~supertrack.character.reference.Reference`.
    """
    lay = JointLayout.of(character)
    n = joint_rot.shape[0]
    dtype = joint_rot.dtype
    qpos = torch.zeros(n, lay.nq, dtype=dtype)
    qvel = torch.zeros(n, lay.nv, dtype=dtype)
    qpos[:, 0:3] = root.pos
    qpos[:, 3:7] = root.rot
    qvel[:, 0:3] = root.vel
    qvel[:, 3:6] = quat_rotate_inv(root.rot, root.ang)
    local = quat_mul(quat_conj(character.body_quat[1:].to(dtype)), joint_rot)  # [N, J, 4]
    ball, hinge = _groups(character)
    if ball.numel():
        qa = torch.tensor(lay.qpos_adr)[ball]
        va = torch.tensor(lay.qvel_adr)[ball]
        qpos[:, qa[:, None] + torch.arange(4)] = local[:, ball - 1]
        qvel[:, va[:, None] + torch.arange(3)] = joint_vel[:, ball - 1]
    if hinge.numel():
        axis = character.hinge_axes[hinge].to(dtype)  # [H, 3]
        qpos[:, torch.tensor(lay.qpos_adr)[hinge]] = (quat_to_rotvec(local[:, hinge - 1]) * axis).sum(-1)
        qvel[:, torch.tensor(lay.qvel_adr)[hinge]] = (joint_vel[:, hinge - 1] * axis).sum(-1)
    return qpos, qvel
