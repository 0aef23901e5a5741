"""The trajectory a player asks for (paper §4.3): from the stick's direction and speed, where the
character should be and face 20, 40 and 60 frames on, by a critically damped spring on the ground
position's velocity and an exponential approach of the facing angle (Holden's "spring-it-on"
formulation: exact for any time step, so one call gives each future sample; the facing's gap halves
every half-life).

Everything is on the ground plane, world frame, ``[..., 2]`` positions and velocities, angles in
radians about +z (0 is +x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from supertrack.control.features import FUTURE


def damping(halflife: float) -> float:
    """The spring's ``y`` (half its damping) for a ``halflife`` in seconds: half the gap is gone after it."""
    return 2.0 * math.log(2.0) / max(halflife, 1e-5)


@dataclass
class GroundState:
    """Where the character's ground frame is and how it moves: ``pos``, ``vel``, ``acc`` ``[..., 2]``
    (m, m/s, m/s^2) and ``facing`` ``[...]`` (rad)."""

    pos: Tensor
    vel: Tensor
    acc: Tensor
    facing: Tensor


def spring(state: GroundState, desired_vel: Tensor, desired_facing: Tensor, halflife: float, dt: float,
           facing_halflife: float | None = None) -> GroundState:
    """The state ``dt`` seconds on: the velocity approaches ``desired_vel`` ``[..., 2]`` critically damped
    (position, velocity and acceleration exact for any ``dt``), the facing approaches
    ``desired_facing`` ``[...]`` by the shorter way round with its own half-life."""
    y = damping(halflife)
    j0 = state.vel - desired_vel
    j1 = state.acc + j0 * y
    e = math.exp(-y * dt)
    pos = e * (-j1 / y**2 - (j0 + j1 * dt) / y) + j1 / y**2 + j0 / y + desired_vel * dt + state.pos
    vel = e * (j0 + j1 * dt) + desired_vel
    acc = e * (state.acc - j1 * y * dt)
    gap = torch.remainder(desired_facing - state.facing + math.pi, 2 * math.pi) - math.pi
    facing = state.facing + gap * (1.0 - 0.5 ** (dt / max(facing_halflife or halflife, 1e-5)))
    return GroundState(pos, vel, acc, facing)


def desired_trajectory(state: GroundState, desired_vel: Tensor, desired_facing: Tensor, fps: float,
                       halflife: float = 0.27, facing_halflife: float | None = None) -> tuple[Tensor, Tensor]:
    """``(positions [..., 3, 2], facing directions [..., 3, 2])``: the spring's state 20, 40 and 60
    frames on (world frame), as the feature database's trajectory samples."""
    pos, facing = [], []
    for k in FUTURE:
        ahead = spring(state, desired_vel, desired_facing, halflife, k / fps, facing_halflife)
        pos.append(ahead.pos)
        facing.append(torch.stack((ahead.facing.cos(), ahead.facing.sin()), dim=-1))
    return torch.stack(pos, dim=-2), torch.stack(facing, dim=-2)


def stick_velocity(direction: Tensor, speed: float) -> Tensor:
    """The desired ground velocity ``[..., 2]`` for a stick ``direction`` ``[..., 2]`` (any length up
    to 1; none held is zero) at full ``speed`` m/s."""
    length = direction.norm(dim=-1, keepdim=True)
    return direction / length.clamp_min(1.0) * speed
