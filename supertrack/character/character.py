"""The simulated character: an MJCF model plus the map between its bodies and the mocap joints.

Every character here has one rigid body per kept mocap joint; body 0 is the root (a free joint),
every other body hangs from its parent on a ball joint (3 DoF) or a hinge (1 DoF) at the body's
origin. PD control is done by MuJoCo itself: each joint is a spring (``stiffness = kp``) whose
rest position ``qpos_spring`` is set to the PD target every control step, with ``damping = kd``
(integrated implicitly); a target velocity adds the force ``kd * target_velocity``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Character:
    """A simulated character and its joint map.

    Fields:
        name: e.g. ``'deepmimic_humanoid'`` or ``'bvh:walk4_subject1'``.
        mjcf: the MuJoCo XML of one character standing on a ground plane.
        body_names: ``[B]`` MuJoCo body names, in order; body 0 is the root.
        body_parents: ``[B]`` parent body index, -1 for the root.
        skeleton_joints: ``[B]`` index of the mocap skeleton joint each body follows.
        joint_dofs: ``[B]`` 'free' (root), 'ball' or 'hinge'.
        hinge_axes: ``[B, 3]`` hinge axis in the body frame (where ``joint_dofs[b] == 'hinge'``).
        body_pos: ``[B, 3]`` body origin in its parent's frame at rest (metres).
        body_quat: ``[B, 4]`` body frame in its parent's frame at rest (w-x-y-z).
        kp: ``[B]`` joint stiffness (N m / rad), 0 for the root. kd: ``[B]`` damping (N m s / rad).
        head: body index whose height decides falls.
        mass: total mass (kg).
    """

    name: str
    mjcf: str
    body_names: list[str]
    body_parents: list[int]
    skeleton_joints: list[int]
    joint_dofs: list[str]
    hinge_axes: Tensor
    body_pos: Tensor
    body_quat: Tensor
    kp: Tensor
    kd: Tensor
    head: int
    mass: float

    @property
    def num_bodies(self) -> int:
        return len(self.body_names)

    @property
    def num_joints(self) -> int:
        """Actuated joints: every body but the root."""
        return len(self.body_names) - 1

    @property
    def hinge_mask(self) -> Tensor:
        """``[J]`` True where the joint (body ``j + 1``) is a hinge."""
        return torch.tensor([d == "hinge" for d in self.joint_dofs[1:]])

    def body_index(self, name: str) -> int:
        try:
            return self.body_names.index(name)
        except ValueError:
            raise ValueError(f"unknown body {name!r}; known: {self.body_names}") from None
