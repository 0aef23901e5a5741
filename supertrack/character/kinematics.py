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


class Kinematics:
    """Forward kinematics and its inverse for one character, index tensors prepared once.

    ``body_states(qpos [N, nq], qvel [N, nv]) -> BodyState [N, B]``; ``joint_coordinates`` is the
    inverse for reference poses.
    """

    def __init__(self, character: Character):
        self.character = character
        self.layout = lay = JointLayout.of(character)
        dofs = character.joint_dofs
        nb = character.num_bodies
        if any(not 0 <= p < b for b, p in enumerate(character.body_parents) if b > 0):
            raise ValueError(f"{character.name}: every body must come after its parent (MuJoCo's order), "
                             f"got parents {character.body_parents}")
        self.ball = torch.tensor([b for b in range(1, nb) if dofs[b] == "ball"], dtype=torch.long)
        self.hinge = torch.tensor([b for b in range(1, nb) if dofs[b] == "hinge"], dtype=torch.long)
        qadr, vadr = torch.tensor(lay.qpos_adr), torch.tensor(lay.qvel_adr)
        self.ball_q = qadr[self.ball][:, None] + torch.arange(4)  # [nball, 4]
        self.ball_v = vadr[self.ball][:, None] + torch.arange(3)  # [nball, 3]
        self.hinge_q, self.hinge_v = qadr[self.hinge], vadr[self.hinge]
        self.identity_frames = bool((character.body_quat[1:] == torch.tensor([1.0, 0, 0, 0])).all())

    def body_states(self, qpos: Tensor, qvel: Tensor) -> BodyState:
        """World body states from joint coordinates. ``qpos [N, nq]``, ``qvel [N, nv]`` -> ``[N, B]``.

        Body by body down the tree, each from its parent, stacked at the end: under ``torch.compile``
        this is one loop over characters with no scatter into half-filled arrays.
        """
        c, lay = self.character, self.layout
        dtype = qpos.dtype
        body_pos, body_quat, axes = c.body_pos.to(dtype), c.body_quat.to(dtype), c.hinge_axes.to(dtype)
        nb = c.num_bodies
        pos, rot, vel, ang = [qpos[:, 0:3]], [quat_normalize(qpos[:, 3:7])], [qvel[:, 0:3]], []
        ang.append(quat_rotate(rot[0], qvel[:, 3:6]))
        for b in range(1, nb):
            p, qa, va = c.body_parents[b], lay.qpos_adr[b], lay.qvel_adr[b]
            if c.joint_dofs[b] == "ball":
                local, local_w = qpos[:, qa : qa + 4], qvel[:, va : va + 3]  # child frame
            else:
                local, local_w = quat_from_axis_angle(axes[b], qpos[:, qa]), axes[b] * qvel[:, va : va + 1]
            if not self.identity_frames:
                local = quat_mul(body_quat[b].expand_as(local), local)
            r = quat_mul(rot[p], local)
            x = pos[p] + quat_rotate(rot[p], body_pos[b].expand_as(pos[p]))
            rot.append(r)
            pos.append(x)
            ang.append(ang[p] + quat_rotate(r, local_w))
            vel.append(vel[p] + torch.linalg.cross(ang[p], x - pos[p], dim=-1))
        return BodyState(*(torch.stack(f, dim=1) for f in (pos, vel, rot, ang)))

    def joint_targets_to_q(self, joint_rot: Tensor, joint_vel: Tensor) -> tuple[Tensor, Tensor]:
        """The joints' part of ``qpos`` and ``qvel`` (root excluded): ``[N, nq - 7]``, ``[N, nv - 6]``."""
        lay = self.layout
        n, dtype = joint_rot.shape[0], joint_rot.dtype
        qpos = torch.empty(n, lay.nq - 7, dtype=dtype)
        qvel = torch.empty(n, lay.nv - 6, dtype=dtype)
        local = joint_rot
        if not self.identity_frames:
            local = quat_mul(quat_conj(self.character.body_quat[1:].to(dtype)), joint_rot)
        if self.ball.numel():
            qpos[:, self.ball_q - 7] = local[:, self.ball - 1]
            qvel[:, self.ball_v - 6] = joint_vel[:, self.ball - 1]
        if self.hinge.numel():
            axis = self.character.hinge_axes[self.hinge].to(dtype)  # [H, 3]
            qpos[:, self.hinge_q - 7] = (quat_to_rotvec(local[:, self.hinge - 1]) * axis).sum(-1)
            qvel[:, self.hinge_v - 6] = (joint_vel[:, self.hinge - 1] * axis).sum(-1)
        return qpos, qvel

    def joint_coordinates(self, root: BodyState, joint_rot: Tensor, joint_vel: Tensor) -> tuple[Tensor, Tensor]:
        """``qpos [N, nq]``, ``qvel [N, nv]`` that put the character in a reference pose.

        ``root``: the root body's state ``[N]`` (fields ``[N, 3]`` / ``[N, 4]``); ``joint_rot [N, J, 4]``
        and ``joint_vel [N, J, 3]`` as in :class:`~supertrack.character.reference.Reference`.
        """
        lay = self.layout
        n, dtype = joint_rot.shape[0], joint_rot.dtype
        qpos = torch.zeros(n, lay.nq, dtype=dtype)
        qvel = torch.zeros(n, lay.nv, dtype=dtype)
        qpos[:, 0:3] = root.pos
        qpos[:, 3:7] = root.rot
        qvel[:, 0:3] = root.vel
        qvel[:, 3:6] = quat_rotate_inv(root.rot, root.ang)
        qpos[:, 7:], qvel[:, 6:] = self.joint_targets_to_q(joint_rot, joint_vel)
        return qpos, qvel
