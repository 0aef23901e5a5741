"""Network inputs: ``Local(X)`` of eq. (1)-(7), PD-target features, and the offline normaliser.

Everything is a pure batched function over ``[..., B, ...]`` body states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.math.quat import quat_conj, quat_mul, quat_rotate_inv, two_axis
from supertrack.sim.terrain import Ground
from supertrack.state import BodyState

UP = (0.0, 0.0, 1.0)


@dataclass
class LocalFeatures:
    """``Local(X)``: the state seen from the root body (eq. 1-7); ``_l`` is the root's frame (a
    :class:`~supertrack.state.BodyState` is the world's).

    ``pos_l [..., B, 3]``, ``vel_l [..., B, 3]``: body positions (from the root) and velocities;
    ``rot_l [..., B, 6]``: two-axis rotations; ``ang_l [..., B, 3]``: angular velocities;
    ``height [..., B]``: height above the ground (world z); ``up_l [..., 3]``: the world up vector.
    """

    pos_l: Tensor
    vel_l: Tensor
    rot_l: Tensor
    ang_l: Tensor
    height: Tensor
    up_l: Tensor

    def flat(self) -> Tensor:
        """``[..., 16 B + 3]`` network input."""
        lead = self.pos_l.shape[:-2]
        parts = (self.pos_l, self.vel_l, self.rot_l, self.ang_l, self.height[..., None])
        return torch.cat([p.reshape(*lead, -1) for p in parts] + [self.up_l], dim=-1)


def local(x: BodyState, ground: Ground | None = None) -> LocalFeatures:
    """``Local(X)`` of body states ``[..., B]`` (eq. 1-7); on rough ``ground``, each body's height is
    above the ground under it (paper §4.2), not world z."""
    root_pos = x.pos[..., :1, :]  # [..., 1, 3]
    root_rot = x.rot[..., :1, :].expand_as(x.rot)  # [..., B, 4]
    up = torch.tensor(UP, dtype=x.pos.dtype, device=x.pos.device).expand_as(x.pos[..., 0, :])
    return LocalFeatures(
        pos_l=quat_rotate_inv(root_rot, x.pos - root_pos),
        vel_l=quat_rotate_inv(root_rot, x.vel),
        rot_l=two_axis(quat_mul(quat_conj(root_rot), x.rot)),
        ang_l=quat_rotate_inv(root_rot, x.ang),
        height=x.pos[..., 2] if ground is None else x.pos[..., 2] - ground(x.pos[..., :2]),
        up_l=quat_rotate_inv(x.rot[..., 0, :], up),
    )


DRIFT_FEATURES = 9  # root_drift's width
DRIFT_SCALE = 0.25  # m and two-axis units: the drift features' fixed normalisation (the data has none: K is K)


def root_drift(sim: BodyState, kin: BodyState) -> Tensor:
    """Where the reference's root is from the simulated one's, in the simulated root's frame (paper §4.2:
    the world-space root position and rotation difference): ``[..., 9]``, the position ``[3]`` and the
    two-axis rotation ``conj(s) (x) k`` less the identity's ``[6]``, each over :data:`DRIFT_SCALE`
    (zero when the two roots coincide)."""
    s_rot = sim.rot[..., 0, :]
    pos = quat_rotate_inv(s_rot, kin.pos[..., 0, :] - sim.pos[..., 0, :])
    rot = two_axis(quat_mul(quat_conj(s_rot), kin.rot[..., 0, :]))
    eye = two_axis(torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=rot.dtype, device=rot.device))
    return torch.cat((pos, rot - eye), dim=-1) / DRIFT_SCALE


def target_features(target_rot: Tensor, target_vel: Tensor) -> Tensor:
    """PD targets as network input: two-axis rotations and velocities, ``[..., J, 4], [..., J, 3] -> [..., 9 J]``."""
    lead = target_rot.shape[:-2]
    return torch.cat((two_axis(target_rot).reshape(*lead, -1), target_vel.reshape(*lead, -1)), dim=-1)


def local_accelerations(x: BodyState, x_next: BodyState, dt: float) -> Tensor:
    """The world model's targets: ``[..., 6 B]`` linear then angular accelerations in the root frame
    of ``x``, from finite differences of velocities."""
    root_rot = x.rot[..., :1, :].expand_as(x.rot)
    acc = quat_rotate_inv(root_rot, (x_next.vel - x.vel) / dt)
    ang_acc = quat_rotate_inv(root_rot, (x_next.ang - x.ang) / dt)
    lead = acc.shape[:-2]
    return torch.cat((acc.reshape(*lead, -1), ang_acc.reshape(*lead, -1)), dim=-1)


def local_next_velocities(x: BodyState, x_next: BodyState) -> Tensor:
    """A velocity world model's targets: ``[..., 6 B]`` linear then angular velocities of ``x_next``
    in the root frame of ``x``."""
    root_rot = x.rot[..., :1, :].expand_as(x.rot)
    vel, ang = quat_rotate_inv(root_rot, x_next.vel), quat_rotate_inv(root_rot, x_next.ang)
    lead = vel.shape[:-2]
    return torch.cat((vel.reshape(*lead, -1), ang.reshape(*lead, -1)), dim=-1)


class Normalizer(nn.Module):
    """Fixed mean and std per feature (buffers, saved with the model). ``x -> (x - mean) / std``."""

    def __init__(self, mean: Tensor, std: Tensor, min_std: float = 0.05):
        super().__init__()
        self.register_buffer("mean", mean.clone().float())
        self.register_buffer("std", std.clone().float().clamp_min(min_std))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std

    def inverse(self, y: Tensor) -> Tensor:
        return y * self.std + self.mean

    @staticmethod
    def fit(x: Tensor, min_std: float = 0.05) -> Normalizer:
        """From samples ``[N, D]``."""
        x = x.reshape(-1, x.shape[-1]).double()
        return Normalizer(x.mean(0), x.std(0), min_std)

    @staticmethod
    def empty(dim: int) -> Normalizer:
        """A placeholder of the right size, for loading saved statistics into."""
        return Normalizer(torch.zeros(dim), torch.ones(dim))


@dataclass
class FeatureStats:
    """The normalisers of every network input and output, computed from the kinematic data."""

    state: Normalizer  # Local(X), [16 B + 3]
    target: Normalizer  # PD targets, [9 J]
    accel: Normalizer  # world model output, [6 B]
    vel: Normalizer  # a velocity world model's output (world_model.predicts=velocity), [6 B]


def fit_stats(reference: Reference, character: Character) -> FeatureStats:
    """Mean and std of ``Local(K)``, of the kinematic joint targets and of the kinematic
    accelerations, over every frame of the reference (METHOD.md §1: offline, kinematic data only)."""
    k = reference.state
    feats = local(k).flat()
    targets = target_features(reference.joint_rot, reference.joint_vel)
    # Accelerations between consecutive frames of the same clip.
    nxt = torch.arange(1, reference.num_frames)
    same = torch.ones(reference.num_frames - 1, dtype=torch.bool)
    ends = (reference.clip_start + reference.clip_len - 1).clamp(max=reference.num_frames - 1)
    same[ends[ends < reference.num_frames - 1]] = False
    prev = nxt - 1
    acc = local_accelerations(k[prev[same]], k[nxt[same]], 1.0 / reference.fps)
    vel = local_next_velocities(k[prev[same]], k[nxt[same]])
    if acc.shape[0] == 0:
        acc = vel = torch.zeros(1, 6 * character.num_bodies)
    return FeatureStats(Normalizer.fit(feats), Normalizer.fit(targets), Normalizer.fit(acc, min_std=0.5),
                        Normalizer.fit(vel))

