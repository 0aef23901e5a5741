"""One character of a run driven live by its policy, a control step at a time: the model behind
``supertrack view`` (and anything else that wants a character to watch), with no drawing in it.

The character tracks one clip from its first frame, deterministically. When it falls it counts the
fall and starts the clip again; a clip that is not cyclic starts again at its end. ``alive_s`` is
the survival clock: the seconds since the last start.

With ``predict = W`` frames (a SuperTrack run), the world model also runs open loop beside the
simulation, as in the paper's Fig. 1: from the simulated state it takes the same PD targets the
simulation gets, frame after frame, and starts again from the simulated state every ``W`` frames;
``predicted()`` is its state now.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from supertrack.errors import SupertrackError
from supertrack.eval.run import Run
from supertrack.sim.shard import GymShard
from supertrack.sim.step import for_watching, has_failed
from supertrack.state import BodyState
from supertrack.viz.ghost import check_place, default_place, placed


@dataclass(frozen=True)
class GeomShape:
    """A geom of the character as drawn: its body (index into the state's bodies), MuJoCo type
    name, size (MuJoCo's), position and rotation (w-x-y-z) in its body's frame, colour."""

    body: int
    kind: str
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    rgba: tuple[float, float, float, float]


def single_shard(run: Run, seed: int = 0) -> GymShard:
    """One character in the run's gym, for watching it (:func:`~supertrack.sim.step.for_watching`)."""
    return GymShard(run.character, run.reference, for_watching(run.config.gym), 1, seed=seed)


def character_shapes(mjcf: str) -> list[GeomShape]:
    """Every geom of the character's bodies (the ground left out), as its MJCF compiles."""
    model = mujoco.MjModel.from_xml_string(mjcf)
    shapes = []
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        if body == 0:
            continue
        kind = mujoco.mjtGeom(int(model.geom_type[g])).name.removeprefix("mjGEOM_").lower()
        shapes.append(GeomShape(body - 1, kind, tuple(float(v) for v in model.geom_size[g]),
                                tuple(float(v) for v in model.geom_pos[g]), tuple(float(v) for v in model.geom_quat[g]),
                                tuple(float(v) for v in model.geom_rgba[g])))
    return shapes


class LiveCharacter:
    """See the module docstring. ``step()`` advances one control step (1/60 s of simulated time)."""

    def __init__(self, run: Run, clip: str | None = None, seed: int = 0, ghost: str | None = None):
        self.run = run
        # where ghost() draws the reference: on the character or in the world (supertrack.viz.ghost)
        self.ghost_place = check_place(ghost or default_place(run.config.gym))
        self.fps = float(run.reference.fps)
        self.shard = single_shard(run, seed)
        self.clip = 0
        self.falls = 0
        self.frames_alive = 0
        self.predict = 0  # frames of each open-loop prediction (0: none)
        self._predicted: BodyState | None = None
        self._predicted_frames = 0
        self.restart(clip)

    @property
    def can_predict(self) -> bool:
        """Whether the run has a world model (a PPO run has none)."""
        return self.run.models.world_model is not None

    @property
    def clips(self) -> list[str]:
        return list(self.run.reference.names)

    @property
    def alive_s(self) -> float:
        return self.frames_alive / self.fps

    def restart(self, clip: str | None = None) -> None:
        """Start ``clip`` (by name; None: the current one) again from its first frame."""
        if clip is not None:
            if clip not in self.clips:
                raise SupertrackError(f"unknown clip {clip!r}; known: {self.clips}")
            self.clip = self.clips.index(clip)
        self.shard.place(torch.tensor([0]), torch.tensor([self.clip]), torch.tensor([0]))
        self.frames_alive = 0
        self._predicted = None

    @torch.no_grad()
    def step(self) -> bool:
        """One control step of the policy; False when the character fell by the evaluation's rule
        (it has started again)."""
        shard = self.shard
        kin_next = shard.kin_next
        start = shard.sim
        targets = shard.control(self.run.models.policy)
        sim = shard.advance()
        self._predict(start, targets.rot, targets.vel)
        self.frames_alive += 1
        self._tracked()
        age = torch.tensor([self.frames_alive])
        if bool(has_failed(sim, kin_next, self.run.character.head, age, self.run.config.gym)[0]):
            self.falls += 1
            self.restart()
            return False
        return True

    def _tracked(self) -> None:
        """After each control step: a clip that is not cyclic starts again at its end (the clock runs on)."""
        ref = self.run.reference
        if not bool(ref.cyclic[self.clip]) and int(self.shard.t[0]) >= int(ref.clip_len[self.clip]) - 1:
            self.shard.place(torch.tensor([0]), torch.tensor([self.clip]), torch.tensor([0]))

    def _predict(self, start: BodyState, target_rot: torch.Tensor, target_vel: torch.Tensor) -> None:
        """Advance the open-loop prediction one frame with the simulation's targets (from ``start``,
        the simulated state, when a new window begins)."""
        if self.predict <= 0 or not self.can_predict:
            self._predicted = None
            return
        if self._predicted is None or self._predicted_frames >= self.predict:
            self._predicted, self._predicted_frames = start, 0
        self._predicted = self.run.models.world_model.step(self._predicted, target_rot, target_vel, 1.0 / self.fps)
        self._predicted_frames += 1

    def predicted(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The world model's open-loop state now, as :meth:`bodies`; None without a prediction."""
        if self._predicted is None:
            return None
        return self._predicted.pos[0].double().numpy(), self._predicted.rot[0].double().numpy()

    @property
    def box_count(self) -> int:
        """Boxes in the character's model (0: the run's gym has none; ``view --boxes KG`` adds them)."""
        return self.shard.box_count

    def throw_box(self) -> None:
        """Throw the next box at the character now (the gym's throw: 2 m away, at its chest)."""
        self.shard.throw_box()

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """The boxes: positions ``[K, 3]`` and rotations ``[K, 4]`` (w-x-y-z), world."""
        return self.shard.boxes(0)

    def bodies(self) -> tuple[np.ndarray, np.ndarray]:
        """The simulated character's bodies: positions ``[B, 3]`` and rotations ``[B, 4]`` (w-x-y-z), world."""
        s = self.shard.sim
        return s.pos[0].double().numpy(), s.rot[0].double().numpy()

    def reference_bodies(self) -> BodyState:
        """The reference's bodies at the character's frame, where the mocap has them: ``[B]``, world."""
        return self.shard.kinematic(0).kin[0]

    def ghost_bodies(self) -> BodyState:
        """:meth:`reference_bodies` drawn at :attr:`ghost_place` (:func:`supertrack.viz.ghost.placed`)."""
        return placed(self.reference_bodies(), self.shard.sim[0], self.ghost_place)

    def ghost(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`ghost_bodies` as :meth:`bodies`: positions ``[B, 3]`` and rotations ``[B, 4]``, world."""
        k = self.ghost_bodies()
        return k.pos.double().numpy(), k.rot.double().numpy()
