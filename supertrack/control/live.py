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
"""

from __future__ import annotations

import math
from collections import deque

import torch
from torch import Tensor

from supertrack.character.character import Character
from supertrack.character.reference import KinematicFrame, poses_on_character
from supertrack.control.matcher import MotionMatcher
from supertrack.control.trajectory import stick_velocity
from supertrack.errors import SupertrackError
from supertrack.eval.run import Run
from supertrack.mocap.skeleton import forward_kinematics
from supertrack.state import BodyState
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
        for _ in range(4):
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


class SteeredCharacter(LiveCharacter):
    """See the module docstring. ``run`` must be on the controller's skeleton (``open_run(path,
    database_spec)`` checks that and gives the reference of the database's takes)."""

    def __init__(self, run: Run, matcher: MotionMatcher, seed: int = 0, ghost: str | None = None):
        self.reference = ControlledReference(matcher, run.character)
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

    def _tracked(self) -> None:
        """After each control step: the controller one frame on, its frames what the shard tracks."""
        ref = self.reference
        ref.advance()
        self.shard.track(ref.now, ref.next)

    def reference_bodies(self) -> BodyState:
        """The controller's pose now (the ghost's, placed by :meth:`ghost_bodies`): ``[B]``, world."""
        return self.reference.now.kin[0]
