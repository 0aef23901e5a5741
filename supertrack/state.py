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
