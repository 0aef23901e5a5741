"""The motion-matching controller as the reference of a live character (paper §4.3): a player steers
the controller, the controller's poses become the kinematic frames the policy tracks, one control
step at a time, and the simulated character follows them in MuJoCo.

:class:`ControlledReference` turns the controller's output into reference frames on the run's
character the way ``build_reference`` turns a clip into them: forward kinematics of each pose as it
comes, then velocities by central differences, so the controller runs one frame ahead of the
frame tracked.
:class:`SteeredCharacter` is :class:`~supertrack.viz.live.LiveCharacter` with that reference in
place of the run's clips: ``steer()`` sets the stick; after a fall the character is put back into
the controller's pose of the moment (the controller walks on). Its ghost is the controller's pose,
drawn where the live character's is (:mod:`supertrack.viz.ghost`): on flat ground, on the character,
since a flat-trained policy tracks the pose, not the controller's place, and drifts away from it.

Left alone, the two drift apart: the policy follows the controller's pose and its turns, not its place
on the ground, so the character's small errors add up (``bench steer``, 2 minutes of the scripted
player on LaFAN1 walk: a median gap of 3.8 m and 53 degrees, up to 20 m), and the player steers the
controller, not the character. With an anchor half-life (the default of ``view --control`` and
``render --control``), after each control step the controller is pulled onto the simulated character
on the ground (:meth:`ControlledReference.follow`): its gap in place and heading halves every
half-life. The pull is a rigid motion of the controller and of the poses it has given, so the pose
the policy tracks, in its own frame, and its velocities are unchanged.
"""

from __future__ import annotations

import math
from collections import deque

import torch
from torch import Tensor

from supertrack.character.character import Character
from supertrack.character.reference import KinematicFrame, poses_on_character
from supertrack.control.matcher import MotionMatcher, yaw_quat
from supertrack.control.trajectory import stick_velocity
from supertrack.errors import SupertrackError
from supertrack.eval.run import Run
from supertrack.math.quat import quat_mul, quat_rotate
from supertrack.mocap.skeleton import forward_kinematics
from supertrack.state import BodyState
from supertrack.viz.ghost import heading_between
from supertrack.viz.live import LiveCharacter

WALK_SPEED = 1.0  # m/s with the stick held; the scripted player's (RandomPlayer) slowest and fastest speeds,
RUN_SPEED = 1.8  # so that a policy trained on a `control record` recording has seen both


class ControlledReference:
    """The controller's poses, as reference frames of ``character``. :meth:`advance` takes the
    player's input and moves one frame on; :attr:`now` and :attr:`next` are ``K`` and ``K_next``
    (batch 1)."""

    def __init__(self, matcher: MotionMatcher, character: Character):
        joints = matcher.skeleton.num_joints
        if max(character.skeleton_joints) >= joints:
            raise SupertrackError(f"the character follows skeleton joint {max(character.skeleton_joints)}; the "
                                  f"controller's skeleton has {joints} joints (is it the run's?)")
        self.matcher = matcher
        self.character = character
        self._joints = torch.tensor(character.skeleton_joints)
        self.desired_vel = torch.zeros(2, dtype=torch.float64)  # m/s, world ground plane
        self.desired_facing = matcher.yaw.clone()  # rad about +z
        # The last four output poses: frames t - 1 .. t + 2, so that t and t + 1 have central differences.
        self._poses: deque[tuple[Tensor, Tensor]] = deque(maxlen=4)
        while len(self._poses) < self._poses.maxlen:
            self._poses.append(self._pose())
        self.now, self.next = self._frames()

    def steer(self, direction: Tensor, run: bool = False) -> None:
        """The stick: ``direction [2]`` on the ground (world frame, length up to 1; zero stops),
        walking or running. The character is asked to face where it goes; stopped, where it faced."""
        direction = direction.double()
        facing = torch.atan2(direction[1], direction[0]) if float(direction.norm()) > 1e-6 else self.desired_facing
        self.ask(stick_velocity(direction, RUN_SPEED if run else WALK_SPEED), facing)

    def ask(self, velocity: Tensor, facing: Tensor) -> None:
        """What a player asks for, directly: ground ``velocity [2]`` (m/s, world) and ``facing`` (rad
        about +z), as the scripted :class:`~supertrack.control.matcher.RandomPlayer` gives them."""
        self.desired_vel = velocity.double()
        self.desired_facing = torch.as_tensor(facing, dtype=torch.float64)

    def gap(self, root_pos_w: Tensor, root_rot_w: Tensor) -> tuple[float, float]:
        """How far the controller's root now is from a root at ``root_pos_w [3]``, ``root_rot_w [4]``
        (world): ``(metres on the ground, radians of heading, signed about +z)``."""
        kin = self.now.kin
        distance = float((root_pos_w[:2].double() - kin.pos[0, 0, :2].double()).norm())
        return distance, _yaw_angle(heading_between(kin.rot[0, 0].double(), root_rot_w.double()))

    def follow(self, root_pos_w: Tensor, root_rot_w: Tensor, fraction: float) -> None:
        """Pull the controller ``fraction`` (0 to 1) of the way onto a root at ``root_pos_w [3]``,
        ``root_rot_w [4]`` (world: the simulated character's) on the ground: turned about the vertical
        through its own root by that fraction of the heading between the two roots, and moved that
        fraction of the way between them. The controller's ground frame, velocity and the four poses it
        has given move alike (a rigid motion), so ``now`` and ``next`` keep their pose and velocities in
        their own frame; heights are kept."""
        if not 0.0 <= fraction <= 1.0:
            raise SupertrackError(f"follow: fraction {fraction:g} is not in [0, 1]")
        distance, angle = self.gap(root_pos_w, root_rot_w)
        if fraction == 0.0 or (distance == 0.0 and angle == 0.0):
            return
        turn = torch.tensor(fraction * angle, dtype=torch.float64)
        q = yaw_quat(turn)
        pivot = self.now.kin.pos[0, 0].double().clone()
        pivot[2] = 0.0
        shift = torch.zeros(3, dtype=torch.float64)
        shift[:2] = fraction * (root_pos_w[:2].double() - pivot[:2])

        def moved(pos_w: Tensor) -> Tensor:  # [..., 3] world points, turned about the pivot and shifted
            return quat_rotate(q.expand(*pos_w.shape[:-1], 4), pos_w.double() - pivot) + pivot + shift

        m = self.matcher
        m.origin = moved(m.origin)
        m.yaw = m.yaw + turn
        m.vel, m.acc = (quat_rotate(q, torch.cat([v, v.new_zeros(1)]))[:2] for v in (m.vel, m.acc))
        self._poses = deque(((moved(pos), quat_mul(q.expand_as(rot), rot)) for pos, rot in self._poses),
                            maxlen=self._poses.maxlen)
        self.now, self.next = self._frames()

    def advance(self) -> None:
        """One frame on: the controller steps with the player's input."""
        self._poses.append(self._pose())
        self.now, self.next = self._frames()

    def _pose(self) -> tuple[Tensor, Tensor]:
        """The controller's next pose, as the world positions ``[B, 3]`` and rotations ``[B, 4]`` of
        the skeleton joints the character's bodies follow."""
        root, rot_l = self.matcher.step(self.desired_vel, self.desired_facing)
        pos_w, rot_w = forward_kinematics(self.matcher.skeleton, root[None].double(), rot_l[None].double())
        return pos_w[0, self._joints], rot_w[0, self._joints]

    def _frames(self) -> tuple[KinematicFrame, KinematicFrame]:
        """Frames t and t + 1 of the four poses, each with its neighbours' central differences."""
        pos = torch.stack([p for p, _ in self._poses])
        rot = torch.stack([q for _, q in self._poses])
        frames = poses_on_character(pos, rot, self.matcher.fps, self.character)
        return frames[0:1], frames[1:2]


def _yaw_angle(q: Tensor) -> float:
    """The angle (radians, in [-pi, pi]) of a rotation ``q [4]`` about +z."""
    return math.remainder(2.0 * math.atan2(float(q[3]), float(q[0])), 2.0 * math.pi)


def follow_fraction(halflife_s: float | None, fps: float) -> float:
    """The share of the gap closed each frame so that it halves every ``halflife_s`` seconds (None or 0:
    no pull)."""
    if halflife_s is None or halflife_s == 0:
        return 0.0
    if halflife_s < 0:
        raise SupertrackError(f"anchor half-life {halflife_s:g} s: 0 (no pull) or more")
    return 1.0 - 0.5 ** (1.0 / (halflife_s * fps))


class SteeredCharacter(LiveCharacter):
    """See the module docstring. ``run`` must be on the controller's skeleton (``open_run(path,
    database_spec)`` checks that and gives the reference of the database's takes). ``anchor_halflife``
    (seconds; None: none): how fast the controller is pulled onto the character."""

    def __init__(self, run: Run, matcher: MotionMatcher, seed: int = 0, ghost: str | None = None,
                 anchor_halflife: float | None = None):
        self.reference = ControlledReference(matcher, run.character)
        self.anchor_halflife = anchor_halflife
        self._follow = follow_fraction(anchor_halflife, matcher.fps)
        super().__init__(run, None, seed, ghost)

    @property
    def clips(self) -> list[str]:
        return ["motion matching (steered)"]

    def steer(self, direction: Tensor, run: bool = False) -> None:
        self.reference.steer(direction, run)

    def ask(self, velocity: Tensor, facing: Tensor) -> None:
        """A player's velocity and facing, directly (:meth:`ControlledReference.ask`)."""
        self.reference.ask(velocity, facing)

    @property
    def desired_heading(self) -> float:
        """The direction the player asks for now, in degrees about +z (0 is +x)."""
        return math.degrees(float(self.reference.desired_facing))

    def restart(self, clip: str | None = None) -> None:
        """Put the character into the controller's pose of the moment (``clip`` is ignored: there is one)."""
        ref = self.reference
        self.shard.place_pose(torch.tensor([0]), ref.now, ref.next)
        self.frames_alive = 0
        self._predicted = None

    def gap(self) -> tuple[float, float]:
        """How far the character has drifted from the controller: ``(metres on the ground, radians of
        heading)`` between the simulated root and the controller's (:meth:`ControlledReference.gap`)."""
        sim = self.shard.sim
        return self.reference.gap(sim.pos[0, 0], sim.rot[0, 0])

    def _tracked(self) -> None:
        """After each control step: the controller pulled onto the character (with an anchor), then one
        frame on, its frames what the shard tracks."""
        ref = self.reference
        if self._follow:
            sim = self.shard.sim
            ref.follow(sim.pos[0, 0], sim.rot[0, 0], self._follow)
        ref.advance()
        self.shard.track(ref.now, ref.next)

    def reference_bodies(self) -> BodyState:
        """The controller's pose now (the ghost's, placed by :meth:`ghost_bodies`): ``[B]``, world."""
        return self.reference.now.kin[0]
