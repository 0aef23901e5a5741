"""A motion-matching controller (paper §4.3): it plays a locomotion database frame by frame and,
every few frames, jumps to the frame whose features best match the pose now and the trajectory the
player asks for; each jump is inertialised.

The character's place on the ground is the database's own root motion, frame after frame, turned
into the character's current ground frame (the "simulation bone" of the database, so feet do not
slide); the player's desired trajectory starts from where the character is and how it moves, so
the two never drift apart. Each output frame is a pose of the database's skeleton: the root's
world position and every joint's local rotation (the root's in the world), what a
:class:`~supertrack.mocap.skeleton.Clip` holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from supertrack.control.features import (
    FUTURE,
    GROUPS,
    MatchConfig,
    MatchDatabase,
    clip_features,
    from_ground,
    ground_frames,
    to_ground,
)
from supertrack.control.inertialize import apply_rotation_offset, decay, rotation_offset
from supertrack.control.trajectory import GroundState, desired_trajectory
from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_from_axis_angle, quat_mul
from supertrack.mocap.skeleton import Clip, forward_kinematics

POSE_FEATURES = GROUPS["foot_pos"] + GROUPS["foot_vel"] + GROUPS["hip_vel"]  # the first 15: the pose's part


def yaw_quat(angle: Tensor) -> Tensor:
    """Rotations ``[..., 4]`` about +z by ``angle`` ``[...]`` radians."""
    axis = torch.zeros(*angle.shape, 3, dtype=angle.dtype)
    axis[..., 2] = 1.0
    return quat_from_axis_angle(axis, angle)


@dataclass
class _Take:
    """One clip as the controller reads it: per frame, its ground frame (origin, facing angle), the
    root's position and rotation relative to that frame, the joints' local rotations, its raw features."""

    origin: Tensor  # [F, 3]
    yaw: Tensor  # [F]
    root_rel: Tensor  # [F, 3]
    root_rot_rel: Tensor  # [F, 4]
    rot_l: Tensor  # [F, J, 4]
    features: Tensor  # [F, 27]


class MotionMatcher:
    """See the module docstring. ``step(desired_vel, desired_facing)`` gives the next frame's pose."""

    def __init__(self, clips: list[Clip], cfg: MatchConfig | None = None, search_every: int = 10,
                 trajectory_halflife: float = 0.27, transition_halflife: float = 0.1):
        if not clips:
            raise SupertrackError("motion matching needs at least one clip")
        self.cfg = cfg or MatchConfig()
        self.skeleton = clips[0].skeleton
        self.fps = float(clips[0].fps)
        self.db = MatchDatabase.build(clips, self.cfg)
        self.takes = [self._take(c) for c in clips]
        self.search_every = search_every
        self.trajectory_halflife = trajectory_halflife
        self.transition_halflife = transition_halflife
        self.clip, self.frame = int(self.db.clip[0]), int(self.db.frame[0])
        take = self.takes[self.clip]
        self.origin = take.origin[self.frame].clone()  # the character's ground frame, world
        self.yaw = take.yaw[self.frame].clone()
        self.vel = torch.zeros(2, dtype=torch.float64)  # its ground velocity, from the root motion
        self.acc = torch.zeros(2, dtype=torch.float64)
        joints = self.skeleton.num_joints
        self.rot_offset = torch.zeros(joints, 3, dtype=torch.float64)  # [J, 3]: joint 0 is the root's relative rotation
        self.rot_offset_vel = torch.zeros(joints, 3, dtype=torch.float64)
        self.pos_offset = torch.zeros(3, dtype=torch.float64)
        self.pos_offset_vel = torch.zeros(3, dtype=torch.float64)
        self.since_search = search_every  # search at the first step
        self.jumps = 0

    def _take(self, clip: Clip) -> _Take:
        skel = clip.skeleton
        pos_w, _ = forward_kinematics(skel, clip.root_pos.double(), clip.rot_l.double())
        cfg = self.cfg
        origin, facing = ground_frames(pos_w, skel.index(cfg.hips), skel.index(cfg.left_hip), skel.index(cfg.right_hip))
        yaw = torch.atan2(facing[:, 1], facing[:, 0])
        root_rel = to_ground(clip.root_pos.double() - origin, facing)
        root_rot_rel = quat_mul(yaw_quat(-yaw), clip.rot_l[:, 0].double())
        feats, _ = clip_features(clip, cfg)
        return _Take(origin, yaw, root_rel, root_rot_rel, clip.rot_l.double(), feats)

    def _query(self, desired_vel: Tensor, desired_facing: Tensor) -> Tensor:
        """The pose's features now and the desired trajectory, in the character's ground frame."""
        state = GroundState(self.origin[:2], self.vel, self.acc, self.yaw)
        pos, facing = desired_trajectory(state, desired_vel.double(), desired_facing.double(), self.fps,
                                         self.trajectory_halflife)
        heading = self._heading()
        traj_pos = to_ground(pos - self.origin[:2], heading)
        traj_dir = to_ground(facing, heading)
        pose = self.takes[self.clip].features[self.frame, :POSE_FEATURES].double()
        return torch.cat([pose, traj_pos.flatten(), traj_dir.flatten()])

    def _heading(self) -> Tensor:
        """The character's facing now as a unit vector ``[2]``."""
        return torch.stack((self.yaw.cos(), self.yaw.sin()))

    def _local_pose(self) -> tuple[Tensor, Tensor]:
        """``(root position in the ground frame [3], rotations [J, 4] with the root's relative)`` of the
        current frame, offsets applied."""
        take = self.takes[self.clip]
        rot = take.rot_l[self.frame].clone()
        rot[0] = take.root_rot_rel[self.frame]
        return take.root_rel[self.frame] + self.pos_offset, apply_rotation_offset(self.rot_offset, rot)

    def _jump(self, clip: int, frame: int) -> None:
        """Go to ``(clip, frame)``, keeping the pose's difference as offsets that then decay."""
        before_pos, before_rot = self._local_pose()
        self.clip, self.frame = clip, frame
        take = self.takes[clip]
        rot = take.rot_l[frame].clone()
        rot[0] = take.root_rot_rel[frame]
        self.rot_offset = rotation_offset(before_rot, rot)
        self.pos_offset = before_pos - take.root_rel[frame]
        self.rot_offset_vel.zero_()
        self.pos_offset_vel.zero_()
        self.jumps += 1

    def step(self, desired_vel: Tensor, desired_facing: Tensor) -> tuple[Tensor, Tensor]:
        """One frame on: ``(root_pos [3], rot_l [J, 4])`` of the skeleton, world. ``desired_vel [2]``
        (m/s, world) and ``desired_facing`` (rad about +z) are what the player asks for now."""
        last = len(self.takes[self.clip].yaw) - 1
        self.since_search += 1
        at_end = self.frame + 1 + max(FUTURE) > last  # the clip's matchable frames are behind: must jump
        if self.since_search >= self.search_every or at_end:
            self.since_search = 0
            clip, frame, _ = self.db.search(self._query(desired_vel, desired_facing))
            if at_end or clip != self.clip or abs(frame - self.frame) > 2:
                self._jump(clip, frame)
        take = self.takes[self.clip]
        f = min(self.frame + 1, len(take.yaw) - 1)
        # The database's root motion from frame f - 1 to f, in the ground frame of f - 1, onto the character's.
        heading = torch.stack((take.yaw[f - 1].cos(), take.yaw[f - 1].sin()))
        step_local = to_ground((take.origin[f] - take.origin[f - 1])[:2], heading)
        step_w = from_ground(step_local, self._heading())
        vel = step_w * self.fps
        self.acc = (vel - self.vel) * self.fps
        self.vel = vel
        self.origin = self.origin + torch.cat([step_w, torch.zeros(1, dtype=torch.float64)])
        turn = torch.remainder(take.yaw[f] - take.yaw[f - 1] + math.pi, 2 * math.pi) - math.pi
        self.yaw = self.yaw + turn
        self.frame = f
        dt = 1.0 / self.fps
        self.rot_offset, self.rot_offset_vel = decay(self.rot_offset, self.rot_offset_vel, self.transition_halflife, dt)
        self.pos_offset, self.pos_offset_vel = decay(self.pos_offset, self.pos_offset_vel, self.transition_halflife, dt)
        root_rel, rot = self._local_pose()
        root_w = self.origin + from_ground(root_rel, self._heading())
        rot = rot.clone()
        rot[0] = quat_mul(yaw_quat(self.yaw), rot[0])
        return root_w, rot


class RandomPlayer:
    """A scripted player for recording: every 1.5 to 4 s (seeded) it picks a new heading, uniform
    around the circle, and a speed from ``speeds`` (0 is a stop); between, it holds the stick. The
    character is asked to face where it goes (when it stops, where it last went)."""

    def __init__(self, seed: int = 0, speeds: tuple[float, ...] = (0.0, 1.0, 1.4, 1.8), fps: float = 60.0):
        self.gen = torch.Generator().manual_seed(seed)
        self.speeds = speeds
        self.fps = fps
        self.frames_left = 0
        self.heading = torch.tensor(0.0, dtype=torch.float64)
        self.speed = 0.0

    def __call__(self) -> tuple[Tensor, Tensor]:
        """The next frame's ``(desired velocity [2], desired facing)``."""
        if self.frames_left <= 0:
            self.frames_left = int(self.fps * (1.5 + 2.5 * float(torch.rand((), generator=self.gen))))
            self.heading = (torch.rand((), generator=self.gen, dtype=torch.float64) * 2 - 1) * math.pi
            self.speed = self.speeds[int(torch.randint(len(self.speeds), (), generator=self.gen))]
        self.frames_left -= 1
        direction = torch.stack((self.heading.cos(), self.heading.sin()))
        return direction * self.speed, self.heading


def record(matcher: MotionMatcher, seconds: float, player: RandomPlayer, name: str = "recording",
           progress=None) -> Clip:
    """``seconds`` of the controller driven by ``player``, as a one-shot clip on the database's skeleton."""
    frames = int(round(seconds * matcher.fps))
    root, rot = [], []
    for i in range(frames):
        p, q = matcher.step(*player())
        root.append(p)
        rot.append(q)
        if progress is not None and (i + 1) % int(60 * matcher.fps) == 0:
            progress(f"  {(i + 1) / matcher.fps / 60:.0f} min recorded, {matcher.jumps} jumps")
    return Clip(name, matcher.skeleton, torch.stack(root), torch.stack(rot), matcher.fps, cyclic=False,
                source=f"<motion matching, {seconds:g} s>", source_fps=matcher.fps)
