"""One shard of the gym: characters tracking a reference in MuJoCo, stepped in the calling thread.

Each character has its own ``MjModel`` copy (its joint springs' rest positions are its PD targets)
and a shard steps all of them together by ``mujoco.rollout``: 4 physics steps at 240 Hz per 60 Hz
control step, with no Python between physics steps. A control step (:meth:`GymShard.step`) asks
the policy for offsets, writes the PD targets into the models (``qpos_spring``) and the target
velocities into ``qfrc_applied`` (``kd * target_velocity``), records the frame (S_t, K_t, T_t),
steps the physics, reads the new state and hands finished episodes out, then restarts those
characters at random reference frames. The tensor maths of all of it is in
:mod:`supertrack.sim.step`; this module is MuJoCo's arrays, the recordings and the resets.
"""

from __future__ import annotations

import contextlib
import copy
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from mujoco import rollout
from torch import Tensor

from supertrack.character.character import Character
from supertrack.character.kinematics import Kinematics
from supertrack.character.reference import KinematicFrame, Reference
from supertrack.errors import SupertrackError
from supertrack.sim.boxes import throw, throw_angles, with_boxes
from supertrack.sim.step import (
    START_POOL,
    Ends,
    GymConfig,
    Placement,
    Policy,
    StepMaths,
    Targets,
    frames_before,
    start_end,
    zero_policy,
)
from supertrack.sim.terrain import with_terrain
from supertrack.state import BodyState, FrameLayout

FALL_MEMORY = 256  # falls a shard remembers for starts before them (GymConfig.fall_starts)
FALL_POOL = 64  # starts before falls drawn and placed at a time


@dataclass
class Episode:
    """One finished episode of one character, ``L`` frames packed as ``rows [L, width]``
    (:class:`~supertrack.state.FrameLayout`); ``clip``: clip index; ``fell``: ended by a fall.

    Views: ``sim``/``kin`` ``[L, B]``, ``target_rot [L, J, 4]``, ``target_vel [L, J, 3]`` (the last
    frame's targets were never applied: they repeat the ones before).
    """

    rows: Tensor
    layout: FrameLayout
    clip: int
    fell: bool
    policy_version: int = -1  # the learner iteration whose weights made its last frames (-1: not stamped)

    @staticmethod
    def pack(sim: BodyState, kin: BodyState, target_rot: Tensor, target_vel: Tensor, clip: int, fell: bool) -> Episode:
        layout = FrameLayout(sim.pos.shape[-2], target_rot.shape[-2])
        return Episode(layout.pack(sim, kin, target_rot, target_vel), layout, clip, fell)

    @property
    def sim(self) -> BodyState:
        return BodyState.from_flat(self.layout.split(self.rows)[0])

    @property
    def kin(self) -> BodyState:
        return BodyState.from_flat(self.layout.split(self.rows)[1])

    @property
    def target_rot(self) -> Tensor:
        return self.layout.split(self.rows)[2]

    @property
    def target_vel(self) -> Tensor:
        return self.layout.split(self.rows)[3]

    @property
    def length(self) -> int:
        return int(self.rows.shape[0])


@dataclass
class ShardClock:
    """Where a shard's time went in ``Gym.step``, summed over its steps (seconds): in MuJoCo
    (``physics``), waiting for its turn (``waiting``), and everything else, its Python (``python``,
    ``on_episode`` included)."""

    steps: int = 0
    total: float = 0.0
    physics: float = 0.0
    waiting: float = 0.0

    @property
    def python(self) -> float:
        return self.total - self.physics - self.waiting


@dataclass
class Tail:
    """The end of a ``Gym.step``: once every other shard is done with its steps, the last one steps
    its physics on a pool of all the gym's threads (MuJoCo hands out chunks of models as threads
    free up), instead of leaving those threads idle while a core the machine slowed catches up."""

    pool: rollout.Rollout
    datas: list  # an MjData per pool thread
    running: int = 0  # shards still in their steps
    lock: threading.Lock = field(default_factory=threading.Lock)


class _Starts:
    """Starts drawn and placed ``size`` at a time (one batched placement; a step resets only a few
    characters), then handed out in order: ``take(count, draw)``, where ``draw(m)`` gives ``m`` new
    ``(clip [m], frame [m], Placement)``."""

    def __init__(self, size: int):
        self.size = size
        self.items: tuple[Tensor, Tensor, Placement] | None = None
        self.at = 0

    def take(self, count: int, draw: Callable[[int], tuple[Tensor, Tensor, Placement]]
             ) -> tuple[Tensor, Tensor, Placement]:
        if self.items is None or self.at + count > self.items[0].numel():
            self.items, self.at = draw(max(self.size, count)), 0
        rows, self.at = slice(self.at, self.at + count), self.at + count
        clip, frame, placed = self.items
        return clip[rows], frame[rows], placed[rows]


class RecentFalls:
    """A shard's last ``size`` falls, each as the ``(clip, frame)`` of the reference it fell on: where
    ``GymConfig.fall_starts`` starts characters again, a little before."""

    def __init__(self, size: int = FALL_MEMORY):
        self.clip = torch.zeros(size, dtype=torch.long)
        self.frame = torch.zeros(size, dtype=torch.long)
        self.added = 0

    def __len__(self) -> int:
        return min(self.added, self.clip.numel())

    def add(self, clip: Tensor, frame: Tensor) -> None:
        """Remember falls ``(clip [K], frame [K])``, the oldest forgotten first."""
        at = (self.added + torch.arange(clip.numel())) % self.clip.numel()
        self.clip[at], self.frame[at] = clip, frame
        self.added += clip.numel()

    def clips(self) -> Tensor:
        """``[len(self)]`` the clip of each remembered fall."""
        return self.clip[: len(self)]

    def draw(self, count: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """``count`` of the remembered falls, uniformly with replacement."""
        pick = torch.randint(len(self), (count,), generator=generator)
        return self.clip[pick], self.frame[pick]


@dataclass
class _Slots:
    """Per-character episode recordings: ``rows [N, max_len, width]``, one packed frame a row
    (:class:`~supertrack.state.FrameLayout`), and ``length [N]`` frames recorded so far."""

    rows: Tensor
    layout: FrameLayout
    length: Tensor


def _geom_lowest(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> float:
    """Lowest z of the given geoms (spheres, capsules, boxes) in the current pose."""
    z = data.geom_xpos[geoms, 2]
    rz = data.geom_xmat[geoms].reshape(-1, 3, 3)[:, 2, :]  # world z row of each geom frame
    size = model.geom_size[geoms]
    gtype = model.geom_type[geoms]
    low = np.where(gtype == mujoco.mjtGeom.mjGEOM_SPHERE, z - size[:, 0], 0.0)
    capsule = z - np.abs(rz[:, 2]) * size[:, 1] - size[:, 0]
    low = np.where(gtype == mujoco.mjtGeom.mjGEOM_CAPSULE, capsule, low)
    low = np.where(gtype == mujoco.mjtGeom.mjGEOM_BOX, z - (np.abs(rz) * size).sum(1), low)
    return float(low.min())


GROUND_CLEARANCE = 1e-4  # m: how far above a bump of the terrain a start's lowest geom is put


class GymShard:
    """Characters tracking a :class:`Reference`, stepped in the calling thread; see the module
    docstring. :class:`Gym` runs one shard per thread."""

    def __init__(self, character: Character, reference: Reference, config: GymConfig, characters: int,
                 seed: int, lift: Tensor | None = None, kinematics: Kinematics | None = None,
                 maths: StepMaths | None = None):
        self.character = character
        self.ref = reference
        self.cfg = config
        n = characters
        mjcf = with_terrain(character.mjcf, config.terrain)
        self.plain = mujoco.MjModel.from_xml_string(mjcf)  # the character alone (no boxes): its lifts
        boxes = config.boxes.mass > 0
        base = mujoco.MjModel.from_xml_string(with_boxes(mjcf, config.boxes)) if boxes else self.plain
        if abs(base.opt.timestep * self.cfg.substeps * reference.fps - 1.0) > 1e-6:
            raise ValueError("physics step x substeps must equal the reference frame time")
        self.model = base
        self.kin = kinematics or Kinematics(character)
        self.layout = self.kin.layout
        # The character's coordinates come first in qpos and qvel, any boxes' after them.
        nq, nv = self.layout.nq, self.layout.nv
        self._qvel_at = 1 + base.nq  # where qvel starts in a state row (after the time and all of qpos)
        self.models = [copy.copy(base) for _ in range(n)]
        self._springs = [m.qpos_spring[7:nq] for m in self.models]  # views into each model's memory
        self.data = mujoco.MjData(base)
        self._ground = base.geom_bodyid == 0  # [ngeom] the world's geoms: the floor or the terrain's copies
        self.lift = reference_lift(self.plain, self.kin, reference) if lift is None else lift
        self.maths = maths or StepMaths(self.kin, reference, self.lift, config)
        self.nstate = mujoco.mj_stateSize(base, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.ncontrol = base.nv
        self.state = np.zeros((n, self.nstate))
        self.state[:, 1 : 1 + base.nq] = base.qpos0  # boxes parked where the model puts them
        self._box_clock = 0  # control steps so far: a box is thrown every boxes.every_s seconds of it
        self._box_every = max(1, int(round(config.boxes.every_s * reference.fps))) if boxes else 0
        self._boxes_thrown = 0  # throws so far, on the clock or not: the next is box (this % count)
        self.boxes_on_clock = True  # throw on the clock (the viewer can turn it off and throw by hand)
        self._box_gen = torch.Generator().manual_seed(seed + 7919)  # throw directions: starts stay as without
        self._out = np.zeros((n, self.cfg.substeps, self.nstate))
        self._sensor = np.zeros((n, self.cfg.substeps, 0))
        self._control = np.zeros((n, self.cfg.substeps, self.ncontrol))
        self._kd_dof = np.asarray(base.dof_damping[:nv], dtype=np.float64).copy()  # kd per character dof
        self.gen = torch.Generator().manual_seed(seed)
        self._uniform = _Starts(START_POOL)  # see _take_starts
        self._before_falls = _Starts(FALL_POOL)
        self.falls = RecentFalls()
        self.from_fall = torch.zeros(n, dtype=torch.bool)  # [N] the episode began before a remembered fall
        self.clip = torch.zeros(n, dtype=torch.long)
        self.t = torch.zeros(n, dtype=torch.long)
        self.done = self.failed = self.timed_out = torch.zeros(n, dtype=torch.bool)  # of the last step
        self.sim: BodyState | None = None
        self._kin_now: BodyState | None = None  # the reference at each character's current frame
        self._next: KinematicFrame | None = None  # and at the next
        cap = (self.cfg.max_frames or 512) + 1
        layout = self.maths.frame_layout
        self.slots = _Slots(torch.zeros(n, cap, layout.width), layout, torch.zeros(n, dtype=torch.long))
        self._rows = torch.arange(n)
        self._ends = Ends.none(n)  # of the last step
        self.turns: threading.Lock | None = None  # shared by a gym's shards: see exclusive()
        self._holding = False
        self.clock = ShardClock()  # filled by Gym.step
        self.last_physics = (0.0, 0.0)  # seconds of the last physics call: in MuJoCo, waiting for the turn
        self.tail: Tail | None = None  # set by Gym: see Tail
        self.reset(torch.arange(n))

    # -- set-up ------------------------------------------------------------------------------
    def _take_starts(self, count: int) -> tuple[Tensor, Tensor, Placement]:
        """The next ``count`` random starts: ``clip [count]``, ``frame [count]`` and their placements
        (as :meth:`StepMaths.place` returns them). Clips are drawn by weight and frames uniformly; with
        ``fall_starts``, that share of them (drawn anew for each start) is instead up to
        ``fall_starts_s`` seconds (uniformly) before one of the shard's remembered falls.

        Each kind is drawn and placed a pool at a time (``START_POOL`` uniform starts, ``FALL_POOL``
        starts before falls, so that those follow the falls of the last few iterations). Also
        ``from_fall [count]``: which of the starts are before a fall.
        """
        share = self.cfg.fall_starts
        if share <= 0 or not len(self.falls):
            return *self._uniform.take(count, self._draw_uniform), torch.zeros(count, dtype=torch.bool)
        before = int((torch.rand(count, generator=self.gen) < share).sum())
        parts = [self._uniform.take(count - before, self._draw_uniform),
                 self._before_falls.take(before, self._draw_before_falls)]
        from_fall = torch.arange(count) >= count - before
        return (torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]),
                Placement.cat([p[2] for p in parts]), from_fall)

    def _draw_uniform(self, m: int) -> tuple[Tensor, Tensor, Placement]:
        ref = self.ref
        clip = torch.multinomial(ref.weights, m, replacement=True, generator=self.gen)
        frame = (torch.rand(m, generator=self.gen) * start_end(ref.clip_len[clip], ref.cyclic[clip])).long()
        return clip, frame, self.maths.place(clip, frame)

    def _draw_before_falls(self, m: int) -> tuple[Tensor, Tensor, Placement]:
        ref = self.ref
        clip, fell_at = self.falls.draw(m, self.gen)
        window = int(round(self.cfg.fall_starts_s * ref.fps))
        back = torch.randint(window + 1, (m,), generator=self.gen)
        frame = frames_before(clip, fell_at, back, ref.clip_len, ref.cyclic)
        return clip, frame, self.maths.place(clip, frame)

    def reset(self, idx: Tensor) -> None:
        """Put characters ``idx`` at random reference starts, lifted clear of the floor."""
        if idx.numel():
            self._put(idx, *self._take_starts(idx.numel()))

    def place(self, idx: Tensor, clip: Tensor, frame: Tensor) -> None:
        """Put characters ``idx`` in the reference pose of ``(clip, frame)``, lifted clear of the floor."""
        self._put(idx, clip, frame, self.maths.place(clip, frame))

    def _put(self, idx: Tensor, clip: Tensor, frame: Tensor, placed: Placement,
             from_fall: Tensor | bool = False) -> None:
        ids = idx.numpy()
        self.state[ids, 0] = 0.0
        self.state[ids, 1 : 1 + self.layout.nq] = placed.qpos.numpy()
        self.state[ids, self._qvel_at : self._qvel_at + self.layout.nv] = placed.qvel.numpy()
        self.clip[idx] = clip
        self.t[idx] = frame
        self.slots.length[idx] = 0
        self.from_fall[idx] = from_fall
        if self.sim is None:  # every character, at construction (copies: the rows may be the pool's)
            self.sim, self._kin_now = placed.sim.map(torch.clone), placed.kin.map(torch.clone)
            self._next = placed.next.map(torch.clone)
        else:
            for name in ("pos", "vel", "rot", "ang"):
                getattr(self.sim, name)[idx] = getattr(placed.sim, name)
                getattr(self._kin_now, name)[idx] = getattr(placed.kin, name)
            self._next[idx] = placed.next
        if self.maths.ground is not None:
            self.sim.pos[idx, :, 2] += torch.from_numpy(self._clear_of_ground(ids)).float()[:, None]

    def _clear_of_ground(self, ids: np.ndarray) -> np.ndarray:
        """Raise characters ``ids`` (their state rows) until no geom is inside the terrain, by MuJoCo's
        own contacts with it (a reference pose raised onto the ground under its root can still have a
        foot inside a bump); the heights they rose by ``[n]``."""
        m, d, spec = self.model, self.data, mujoco.mjtState.mjSTATE_FULLPHYSICS
        rises = np.zeros(len(ids))
        for k, i in enumerate(ids):
            for _ in range(4):
                mujoco.mj_setState(m, d, self.state[i], spec)
                mujoco.mj_kinematics(m, d)
                mujoco.mj_collision(m, d)
                depth = max((-float(c.dist) for c in d.contact[: d.ncon] if self._ground[c.geom1] or
                             self._ground[c.geom2]), default=0.0)
                if depth <= GROUND_CLEARANCE:
                    break
                self.state[i, 3] += depth + GROUND_CLEARANCE  # the root's z in qpos (after the time)
                rises[k] += depth + GROUND_CLEARANCE
        return rises

    def place_pose(self, idx: Tensor, here: KinematicFrame, nxt: KinematicFrame) -> None:
        """Put characters ``idx`` in given reference poses ``here`` (``K [n, B]``, a live controller's,
        say; ``nxt`` one frame on), lifted clear of the floor; their clip clocks start again at 0."""
        lift = pose_lift(self.plain, self.kin, here)
        self._put(idx, self.clip[idx].clone(), torch.zeros_like(idx), self.maths.place_pose(here, nxt, lift))

    def track(self, now: KinematicFrame, nxt: KinematicFrame) -> None:
        """Track given reference frames from here on instead of the clips': ``now`` (``K [N, B]``, the
        frame the characters are at) and ``nxt`` (``K_next``, what the next :meth:`control` targets):
        a live controller's output, one frame at a time. Call after each :meth:`advance`. (Copies: a
        restart writes into the shard's frames.)"""
        ground = self.maths.on_ground
        self._kin_now, self._next = ground(now).kin.map(torch.clone), ground(nxt).map(torch.clone)

    def coordinates(self) -> tuple[Tensor, Tensor]:
        """Views of every character's ``qpos [N, nq]`` and ``qvel [N, nv]`` in the state array."""
        nq, nv, at = self.layout.nq, self.layout.nv, self._qvel_at
        return torch.from_numpy(self.state[:, 1 : 1 + nq]), torch.from_numpy(self.state[:, at : at + nv])

    def boxes(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Character ``i``'s boxes: positions ``[K, 3]`` and rotations ``[K, 4]`` (w-x-y-z), world
        (``K`` = :attr:`box_count`; parked ones 10 m below the ground)."""
        q = self.state[i, 1 + self.layout.nq : self._qvel_at].reshape(self.box_count, 7)
        return q[:, :3].copy(), q[:, 3:].copy()

    def qpos(self, i: int) -> np.ndarray:
        """A copy of character ``i``'s whole ``qpos``: its own coordinates, then its boxes' (if any)."""
        return self.state[i, 1 : self._qvel_at].copy()

    @property
    def kin_next(self) -> BodyState:
        """The reference one frame after each character's current frame, ``K_next [N, B]``."""
        return self._next.kin

    # -- stepping ----------------------------------------------------------------------------
    def kinematic(self, offset: int = 0) -> KinematicFrame:
        """Reference at each character's time plus ``offset`` frames (``K [N, B]``, joint rotations and velocities)."""
        return self.maths.on_ground(self.ref.lookup(self.clip, self.t + offset))

    @torch.no_grad()
    def step(self, policy: Policy = zero_policy,
             after_physics: Callable[[BodyState, BodyState], None] | None = None) -> list[Episode]:
        """One control step for every character; returns the episodes that finished.

        ``after_physics(S_{t+1}, K_{t+1})``, if given, sees the new states before finished
        characters are reset (a reward, say); ``done``/``fell``/``timed_out`` then say who ended.
        """
        kin_next = self._next.kin
        self._record(self.control(policy).row)
        self.advance()
        self._kin_now = kin_next
        if after_physics is not None:
            after_physics(self.sim, kin_next)
        return self._finish(kin_next)

    def control(self, policy: Policy) -> Targets:
        """Ask ``policy`` for offsets and set the PD targets they give (and the target velocities);
        the targets hold the frame's record row too. ``K_next`` is :attr:`kin_next`."""
        targets = self.maths.targets(policy(self.sim, self._next.kin), self._next, self.sim, self._kin_now)
        self._set_springs(targets.springs, targets.dof_vel)
        return targets

    def advance(self) -> BodyState:
        """Step the physics through one control step and read the new state ``S [N, B]`` (and the
        reference one frame on, for the next control step). With boxes, throws first when one is due."""
        if self._box_every:
            self._throw_boxes()
        self.physics()
        self.t += 1
        tracked = self._next.kin  # the reference this step tracked
        out = self.maths.advance(*self.coordinates(), self.clip, self.t, tracked, self.slots.length)
        self.sim, self._next, self._ends = out.sim, out.next, out.ends
        return self.sim

    def _throw_boxes(self) -> None:
        """Every ``boxes.every_s`` seconds of the shard's clock, :meth:`throw_box` (unless
        ``boxes_on_clock`` is off)."""
        self._box_clock += 1
        if self._box_clock % self._box_every == 0 and self.boxes_on_clock:
            self.throw_box()

    @property
    def box_count(self) -> int:
        """Boxes in each character's model (0: none, ``boxes.mass`` is 0)."""
        return self.cfg.boxes.count if self._box_every else 0

    def throw_box(self) -> None:
        """Throw the next of each character's boxes (the oldest) now (:func:`~supertrack.sim.boxes.throw`):
        from a random horizontal direction at its chest (halfway between root and head), aimed where the
        chest will be on arrival at its current root velocity."""
        if not self.box_count:
            raise SupertrackError("no boxes to throw: the gym's boxes.mass is 0 (give --boxes KG)")
        cfg, sim, n = self.cfg.boxes, self.sim, len(self.models)
        k = self._boxes_thrown % cfg.count
        self._boxes_thrown += 1
        chest = 0.5 * (sim.pos[:, 0] + sim.pos[:, self.character.head]).double()  # [N, 3]
        aim = chest + cfg.flight_s * sim.vel[:, 0].double()
        start, vel = throw(aim, throw_angles(n, self._box_gen), cfg)
        q, v = 1 + self.layout.nq + 7 * k, self._qvel_at + self.layout.nv + 6 * k  # box k's free joint
        self.state[:, q : q + 3] = start.numpy()
        self.state[:, q + 3 : q + 7] = (1.0, 0.0, 0.0, 0.0)
        self.state[:, v : v + 3] = vel.numpy()
        self.state[:, v + 3 : v + 6] = 0.0

    def apply_targets(self, target_rot: Tensor, target_vel: Tensor) -> None:
        """Set given PD targets: ``target_rot [N, J, 4]`` (each joint in its parent body's frame),
        ``target_vel [N, J, 3]`` (child frame)."""
        springs, dof_vel = self.kin.joint_targets_to_q(target_rot.double(), target_vel.double())
        self._set_springs(springs, dof_vel)

    def push(self, force_w: Tensor | None) -> None:
        """An external force ``[N, 3]`` (world frame, newtons) on each character's root body at its
        frame origin, from the next physics step on until changed; ``None``: no force. (On the free
        joint's translational dofs the generalised force is the force itself.)"""
        self._control[:, :, 0:3] = 0.0 if force_w is None else force_w.double().numpy()[:, None, :]

    def _set_springs(self, springs: Tensor, dof_vel: Tensor) -> None:
        """``springs [N, nq - 7]`` into each model's ``qpos_spring``; ``kd * dof_vel`` as forces."""
        for view, row in zip(self._springs, springs.numpy(), strict=True):
            view[:] = row
        self._control[:, :, 6 : self.layout.nv] = (dof_vel.numpy() * self._kd_dof[6:])[:, None, :]

    @contextlib.contextmanager
    def exclusive(self):
        """Inside, this shard's Python runs only while no other shard of the gym runs Python: it
        takes turns (``self.turns``) and gives its turn away only while MuJoCo steps. One clean
        hand-over a step instead of the GIL passing back and forth at every torch call."""
        if self.turns is None:
            yield
            return
        with self.turns:
            self._holding = True
            try:
                yield
            finally:
                self._holding = False

    def physics(self) -> None:
        """``substeps`` physics steps of every character, in MuJoCo's thread pool."""
        if self._holding:
            self.turns.release()
        t0 = time.perf_counter()
        try:
            tail = self.tail
            if tail is not None and tail.running == 1:  # the other shards are done: all threads for this one
                run_physics(tail.pool, self.models, tail.datas, self.state, self._control, self._out, self._sensor,
                            len(tail.datas))
            else:
                run_physics(None, self.models, [self.data], self.state, self._control, self._out, self._sensor, 1)
        finally:
            t1 = time.perf_counter()
            if self._holding:
                self.turns.acquire()
            self.last_physics = (t1 - t0, time.perf_counter() - t1)  # in MuJoCo, then waiting for the turn
        self.state[:] = self._out[:, -1]

    def _record(self, row: Tensor) -> None:
        """Append each character's packed frame ``row [N, D]`` to its episode."""
        s = self.slots
        s.rows[self._rows, s.length] = row
        s.length += 1

    def _finish(self, kin: BodyState) -> list[Episode]:
        """End episodes that are over, hand them out, and reset those characters."""
        ends = self._ends
        done, fell = ends.done, ends.fallen
        self.done, self.failed, self.timed_out = done, ends.failed, ends.timed_out  # failed: fell or diverged
        idx = torch.nonzero(done).flatten()
        if idx.numel() == 0:
            return []
        s = self.slots
        n = s.length[idx]
        # Close each episode with its final state (its targets, never applied, repeat the last ones).
        _, _, last_rot, last_vel = s.layout.split(s.rows[idx, n - 1])
        s.rows[idx, n] = s.layout.pack(self.sim[idx], kin[idx], last_rot, last_vel)
        episodes = [Episode(s.rows[i, : k + 1].clone(), s.layout, c, f)
                    for i, k, c, f in zip(idx.tolist(), n.tolist(), self.clip[idx].tolist(), fell[idx].tolist(),
                                          strict=True)]
        if self.cfg.fall_starts > 0:
            down = fell[idx] if self.cfg.fall_memory == "all" else fell[idx] & ~self.from_fall[idx]
            self.falls.add(self.clip[idx[down]], self.t[idx[down]])
        self.reset(idx)
        return episodes


def reference_lift(model: mujoco.MjModel, kin: Kinematics, ref: Reference) -> Tensor:
    """``[F]`` height to add to each reference frame so that no geom is below the floor."""
    return pose_lift(model, kin, KinematicFrame(ref.state, ref.joint_rot, ref.joint_vel))


def pose_lift(model: mujoco.MjModel, kin: Kinematics, frames: KinematicFrame) -> Tensor:
    """``[F]`` height to add to each of ``frames`` (``[F, B]``) so that no geom is below the floor."""
    data = mujoco.MjData(model)
    geoms = np.nonzero(model.geom_bodyid > 0)[0]
    qpos, _ = kin.joint_coordinates(frames.kin[:, 0], frames.joint_rot.double(), frames.joint_vel.double())
    lift = np.zeros(qpos.shape[0])
    for f in range(qpos.shape[0]):
        data.qpos[:] = qpos[f].numpy()
        mujoco.mj_kinematics(model, data)
        lift[f] = max(0.0, -_geom_lowest(model, data, geoms))
    return torch.tensor(lift, dtype=torch.float32)


def run_physics(pool, models, datas, state, control, out, sensor, threads: int) -> None:
    """Step each model from its row of ``state [N, nstate]`` for ``out.shape[1]`` physics steps
    with ``control [N, steps, nv]`` as ``qfrc_applied``; results into ``out [N, steps, nstate]``."""
    spec = mujoco.mjtState.mjSTATE_QFRC_APPLIED.value
    nstep = out.shape[1]
    if pool is not None:
        pool.rollout(models, datas, state, control, control_spec=spec, skip_checks=True, nstep=nstep,
                     state=out, sensordata=sensor, chunk_size=max(1, len(models) // (4 * threads)))
    else:
        rollout.rollout(models, datas[0], state, control, control_spec=spec, skip_checks=True,
                        nstep=nstep, state=out, sensordata=sensor)


