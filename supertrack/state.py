"""The character state that flows between the gym, the buffer and the learner."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor


@dataclass
class BodyState:
    """Rigid-body state of a character, world frame, any leading batch shape ``[...]``.

    Fields:
        pos: ``[..., B, 3]`` body origin position (m).
        vel: ``[..., B, 3]`` linear velocity of the body origin (m/s).
        rot: ``[..., B, 4]`` body rotation, w-x-y-z.
        ang: ``[..., B, 3]`` angular velocity (rad/s).
    """

    pos: Tensor
    vel: Tensor
    rot: Tensor
    ang: Tensor

    def map(self, fn) -> BodyState:
        """Apply ``fn`` to every field (indexing, ``.to(device)``, ...)."""
        return BodyState(*(fn(getattr(self, f.name)) for f in fields(self)))

    def __getitem__(self, idx) -> BodyState:
        return self.map(lambda t: t[idx])

    @staticmethod
    def stack(states: list[BodyState], dim: int = 0) -> BodyState:
        return BodyState(*(torch.stack([getattr(s, f.name) for s in states], dim) for f in fields(BodyState)))

    @staticmethod
    def cat(states: list[BodyState], dim: int = 0) -> BodyState:
        return BodyState(*(torch.cat([getattr(s, f.name) for s in states], dim) for f in fields(BodyState)))

    def flat(self) -> Tensor:
        """``[..., B, 13]``: pos, vel, rot, ang concatenated (for storage)."""
        return torch.cat((self.pos, self.vel, self.rot, self.ang), dim=-1)

    @staticmethod
    def from_flat(x: Tensor) -> BodyState:
        """Inverse of :meth:`flat`."""
        return BodyState(x[..., 0:3], x[..., 3:6], x[..., 6:10], x[..., 10:13])


@dataclass(frozen=True)
class FrameLayout:
    """One recorded frame ``(S, K, T)`` packed in a row of ``26 B + 7 J`` floats: S and K
    (``B x 13`` each, as :meth:`BodyState.flat`), the target rotations (``J x 4``) and the target
    velocities (``J x 3``) side by side, so that a frame is written or copied in one go."""

    bodies: int
    joints: int

    @property
    def width(self) -> int:
        return 26 * self.bodies + 7 * self.joints

    def pack(self, sim: BodyState, kin: BodyState, target_rot: Tensor, target_vel: Tensor) -> Tensor:
        """Rows ``[..., width]`` from ``S, K [..., B]``, ``target_rot [..., J, 4]``, ``target_vel [..., J, 3]``."""
        return torch.cat((sim.flat().flatten(-2), kin.flat().flatten(-2), target_rot.flatten(-2),
                          target_vel.flatten(-2)), dim=-1)

    def split(self, rows: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Views of ``rows [..., width]``: ``(S [..., B, 13], K [..., B, 13], target_rot [..., J, 4],
        target_vel [..., J, 3])`` (S and K flat, see :meth:`BodyState.from_flat`)."""
        b, j = 13 * self.bodies, self.joints
        body = (self.bodies, 13)
        r = 2 * b + 4 * j  # where the target velocities start
        return (rows[..., :b].unflatten(-1, body), rows[..., b : 2 * b].unflatten(-1, body),
                rows[..., 2 * b : r].unflatten(-1, (j, 4)), rows[..., r:].unflatten(-1, (j, 3)))
