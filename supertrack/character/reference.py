"""The kinematic reference: a database's clips read off onto a character's bodies.

For every frame (60 Hz) of every clip this holds the world state K of the character's bodies and
the local joint rotations and velocities that PD targets are built from. Velocities are central
finite differences (angular ones from the quaternion log); cyclic clips wrap around, and their
root travel per cycle is kept so that looping carries the root on.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from supertrack.character.character import Character
from supertrack.math.quat import (
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_rotate_inv,
    quat_to_rotvec,
    quat_unroll,
)
from supertrack.mocap.skeleton import Clip, forward_kinematics
from supertrack.state import BodyState


@dataclass
class KinematicFrame:
    """The reference at a batch of ``(clip, t)``: what a control step tracks and builds PD targets from.

    Fields:
        kin: ``[N, B]`` world body states K.
        joint_rot: ``[N, J, 4]`` joint rotations, body ``j+1`` in its parent's frame.
        joint_vel: ``[N, J, 3]`` joint angular velocities in the child body's frame (rad/s).
    """

    kin: BodyState
    joint_rot: Tensor
    joint_vel: Tensor

    def map(self, fn) -> KinematicFrame:
        """Apply ``fn`` to every tensor (indexing rows, cloning, ...)."""
        return KinematicFrame(self.kin.map(fn), fn(self.joint_rot), fn(self.joint_vel))

    def __getitem__(self, idx) -> KinematicFrame:
        return self.map(lambda t: t[idx])

    def __setitem__(self, idx, value: KinematicFrame) -> None:
        """Overwrite rows ``idx`` in place with ``value``'s."""
        for name in ("pos", "vel", "rot", "ang"):
            getattr(self.kin, name)[idx] = getattr(value.kin, name)
        self.joint_rot[idx] = value.joint_rot
        self.joint_vel[idx] = value.joint_vel

    @staticmethod
    def cat(frames: list[KinematicFrame]) -> KinematicFrame:
        return KinematicFrame(BodyState.cat([f.kin for f in frames]), torch.cat([f.joint_rot for f in frames]),
                              torch.cat([f.joint_vel for f in frames]))


@dataclass
class Reference:
    """Reference frames of many clips on one character, concatenated over clips.

    Fields:
        state: world body states, ``[F, B, ...]`` (see :class:`BodyState`).
        joint_rot: ``[F, J, 4]`` joint rotations, body ``j+1`` in its parent's frame.
        joint_vel: ``[F, J, 3]`` joint angular velocities in the child body's frame (rad/s).
        clip_start: ``[C]`` first frame of each clip; ``clip_len``: ``[C]`` frames per clip (for a
            cyclic clip: per cycle, the last frame, equal to the first, dropped).
        cyclic: ``[C]`` bool; ``carry``: ``[C, 3]`` root travel per cycle (m), zero if not cyclic.
        weights: ``[C]`` sampling weights; ``names``: clip names.
        fps: frame rate (60).
    """

    state: BodyState
    joint_rot: Tensor
    joint_vel: Tensor
    clip_start: Tensor
    clip_len: Tensor
    cyclic: Tensor
    carry: Tensor
    weights: Tensor
    names: list[str]
    fps: float

    @property
    def num_frames(self) -> int:
        return int(self.state.pos.shape[0])

    def only(self, c: int) -> Reference:
        """Clip ``c`` alone, as a reference of one clip (views of this one's rows, no copies)."""
        rows = slice(int(self.clip_start[c]), int(self.clip_start[c] + self.clip_len[c]))
        return Reference(self.state[rows], self.joint_rot[rows], self.joint_vel[rows],
                         torch.zeros(1, dtype=self.clip_start.dtype), self.clip_len[c:c + 1], self.cyclic[c:c + 1],
                         self.carry[c:c + 1], torch.ones(1), [self.names[c]], self.fps)

    def frame_index(self, clip: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """Row of frame ``t`` of ``clip`` and the root shift from looping. ``[N] -> [N], [N, 3]``.

        ``t`` may run past the end of a cyclic clip (it loops); for other clips it is clamped.
        """
        length = self.clip_len[clip]
        cyc = self.cyclic[clip]
        cycles = torch.where(cyc, torch.div(t, length, rounding_mode="floor"), torch.zeros_like(t))
        local = torch.where(cyc, t - cycles * length, t.clamp(max=length - 1))
        shift = cycles.to(self.carry.dtype)[:, None] * self.carry[clip]
        return self.clip_start[clip] + local, shift

    def clip_frame(self, clip: Tensor, t: Tensor) -> Tensor:
        """Frame ``t`` of ``clip`` counted within the clip (a cyclic clip's within its loop, others
        clamped to their last frame), as :meth:`frame_index` finds it. ``[N] -> [N]``."""
        row, _ = self.frame_index(clip, t)
        return row - self.clip_start[clip]

    def lookup(self, clip: Tensor, t: Tensor) -> KinematicFrame:
        """Kinematic state, joint rotations and joint velocities at ``(clip, t)``, batch ``[N]``."""
        row, shift = self.frame_index(clip, t)
        s = self.state[row]
        s = BodyState(s.pos + shift[:, None, :], s.vel, s.rot, s.ang)
        return KinematicFrame(s, self.joint_rot[row], self.joint_vel[row])


def _central_diff(x: Tensor, prev: Tensor, nxt: Tensor, fps: float) -> Tensor:
    """``(x[i+1] - x[i-1]) * fps / 2`` with given neighbours beyond both ends. ``x: [F, ...]``."""
    ext = torch.cat((prev[None], x, nxt[None]), 0)
    return (ext[2:] - ext[:-2]) * (0.5 * fps)


def _ang_diff(q: Tensor, prev: Tensor, nxt: Tensor, fps: float) -> Tensor:
    ext = torch.cat((prev[None], q, nxt[None]), 0)
    return quat_to_rotvec(quat_mul(ext[2:], quat_conj(ext[:-2]))) * (0.5 * fps)


def joint_targets(character: Character, kin: BodyState) -> tuple[Tensor, Tensor]:
    """Joint rotations (body ``j+1`` in its parent's frame) and joint angular velocities (in the
    child's frame) of body states ``[..., B]``: ``[..., J, 4]``, ``[..., J, 3]``. Hinges keep only
    the part about their axis."""
    parents = torch.tensor(character.body_parents[1:], device=kin.rot.device)
    rot, ang = kin.rot, kin.ang
    joint_rot = quat_normalize(quat_mul(quat_conj(rot[..., parents, :]), rot[..., 1:, :]))
    joint_vel = quat_rotate_inv(rot[..., 1:, :], ang[..., 1:, :] - ang[..., parents, :])
    hinge = character.hinge_mask.to(kin.rot.device)
    if hinge.any():
        axes = character.hinge_axes[1:].to(rot)
        along = (joint_rot[..., 1:] * axes).sum(-1, keepdim=True)
        hinge_rot = quat_normalize(torch.cat((joint_rot[..., :1], along * axes), -1))
        joint_rot = torch.where(hinge[:, None], hinge_rot, joint_rot)
        joint_vel = torch.where(hinge[:, None], (joint_vel * axes).sum(-1, keepdim=True) * axes, joint_vel)
    return joint_rot, joint_vel


def poses_on_character(pos: Tensor, rot: Tensor, fps: float, character: Character) -> KinematicFrame:
    """Reference frames of consecutive body poses ``pos [F, B, 3]``, ``rot [F, B, 4]`` (world, each
    body the skeleton joint it follows; ``F >= 3``) at their interior frames ``1 .. F - 2``, with
    velocities by central differences as :func:`clip_on_character`'s: ``[F - 2, B]``. For poses that
    come one at a time (a live controller's)."""
    pos, rot = pos.double(), quat_unroll(rot.double(), 0)
    vel = _central_diff(pos[1:-1], pos[0], pos[-1], fps)
    ang = _ang_diff(rot[1:-1], rot[0], rot[-1], fps)
    state = BodyState(pos[1:-1], vel, rot[1:-1], ang)
    joint_rot, joint_vel = joint_targets(character, state)
    return KinematicFrame(state.map(torch.Tensor.float), joint_rot.float(), joint_vel.float())


def clip_on_character(clip: Clip, character: Character) -> tuple[BodyState, Tensor, Tensor, Tensor]:
    """One clip's reference on ``character``: ``(state [F', B], joint_rot, joint_vel, carry [3])``.

    A cyclic clip drops its last frame (which equals the first after ``make_seamless``) and its
    velocities wrap around the seam.
    """
    pos_all, rot_all = forward_kinematics(clip.skeleton, clip.root_pos.double(), clip.rot_l.double())
    idx = torch.tensor(character.skeleton_joints)
    pos, rot = pos_all[:, idx], quat_unroll(rot_all[:, idx], 0)  # [F, B, 3], [F, B, 4]
    fps = clip.fps
    if clip.cyclic and clip.num_frames >= 3:
        carry = pos[-1, 0] - pos[0, 0]
        carry[2] = 0.0
        pos, rot = pos[:-1], rot[:-1]
        vel = _central_diff(pos, pos[-1] - carry, pos[0] + carry, fps)
        ang = _ang_diff(rot, rot[-1], rot[0], fps)
    else:
        carry = torch.zeros(3, dtype=pos.dtype)
        if pos.shape[0] >= 2:
            # One-sided differences at the ends: extrapolate a neighbour linearly.
            vel = _central_diff(pos, 2 * pos[0] - pos[1], 2 * pos[-1] - pos[-2], fps)
            ang = _ang_diff(
                rot,
                quat_mul(rot[0], quat_mul(quat_conj(rot[1]), rot[0])),
                quat_mul(rot[-1], quat_mul(quat_conj(rot[-2]), rot[-1])),
                fps,
            )
        else:
            vel, ang = torch.zeros_like(pos), torch.zeros_like(pos)
    joint_rot, joint_vel = joint_targets(character, BodyState(pos, vel, rot, ang))
    state = BodyState(pos.float(), vel.float(), rot.float(), ang.float())
    return state, joint_rot.float(), joint_vel.float(), carry.float()


def build_reference(clips: list[Clip], character: Character, weights: list[float] | None = None) -> Reference:
    """Concatenate every clip's reference on ``character``; ``weights`` default to clip durations."""
    if not clips:
        raise ValueError("no clips to build a reference from")
    parts = [clip_on_character(c, character) for c in clips]
    lens = torch.tensor([p[0].pos.shape[0] for p in parts])
    if weights is None:
        weights = [float(n) for n in lens]
    return Reference(
        state=BodyState.cat([p[0] for p in parts]),
        joint_rot=torch.cat([p[1] for p in parts]),
        joint_vel=torch.cat([p[2] for p in parts]),
        clip_start=torch.cumsum(lens, 0) - lens,
        clip_len=lens,
        cyclic=torch.tensor([c.cyclic and c.num_frames >= 3 for c in clips]),
        carry=torch.stack([p[3] for p in parts]),
        weights=torch.tensor(weights, dtype=torch.float32),
        names=[c.name for c in clips],
        fps=clips[0].fps,
    )
