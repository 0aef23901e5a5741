"""The gym: many characters tracking random clips in MuJoCo, PD control at every physics step.

Each character has its own ``MjModel`` copy (its joint springs' rest positions are its PD targets)
and all are stepped together by ``mujoco.rollout`` on a thread pool: 4 physics steps at 240 Hz per
60 Hz control step, with no Python between physics steps. Per control step the gym

1. asks the policy for offsets given the simulated state S_t and the next reference frame K_{t+1},
2. builds the PD targets T_t from K_{t+1} and writes them into the models (``qpos_spring``) and
   the target velocities into ``qfrc_applied`` (``kd * target_velocity``),
3. steps the physics and reads the new state S_{t+1} from ``qpos``/``qvel``,
4. records (S_t, K_t, T_t), ends episodes (512 frames; or after 48 frames if the head is more than
   0.25 m off the reference height; or at the end of a non-cyclic clip) and hands finished
   episodes to the caller, then resets those characters at a random reference frame.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from mujoco import rollout
from torch import Tensor

from supertrack.character.character import Character
from supertrack.character.kinematics import Kinematics
from supertrack.character.reference import Reference
from supertrack.math.targets import ALPHA, mask_hinges, pd_targets
from supertrack.state import BodyState

Policy = Callable[[BodyState, BodyState], Tensor]
"""``policy(S [N, B], K_next [N, B]) -> offsets [N, J, 3]``."""


def zero_policy(sim: BodyState, kin_next: BodyState) -> Tensor:
    """Offsets of zero: plain PD towards the mocap, the floor every learned policy must beat."""
    n, b = sim.pos.shape[:2]
    return torch.zeros(n, b - 1, 3)


@dataclass
class GymConfig:
    """Settings of the gym (METHOD.md §4)."""

    characters: int = 256  # characters simulated in parallel
    threads: int = 2  # shards of characters, each stepped by its own thread
    substeps: int = 4  # physics steps (240 Hz) per control step (60 Hz)
    max_frames: int = 512  # an episode ends at this length (0: no cap, as in evaluation)
    min_frames: int = 48  # falls are not checked before this many frames
    fall_height: float = 0.25  # m: head height off the reference by more than this is a fall
    alpha: float = ALPHA  # rad, offset scale
    target_velocity: bool = True  # feed the reference joint velocities as PD target velocities
    compile: bool = False  # torch.compile the per-step state reading (faster steps, ~1 min to start)
    seed: int = 0


@dataclass
class Episode:
    """One finished episode of one character, ``L`` frames.

    ``sim``/``kin``: ``[L, B, ...]``; ``target_rot [L, J, 4]``, ``target_vel [L, J, 3]`` (the last
    frame's targets were never applied); ``clip``: clip index; ``fell``: ended by a fall.
    """

    sim: BodyState
    kin: BodyState
    target_rot: Tensor
    target_vel: Tensor
    clip: int
    fell: bool

    @property
    def length(self) -> int:
        return int(self.sim.pos.shape[0])


@dataclass
class _Slots:
    """Per-character episode recordings, ``[N, max_len, ...]``."""

    sim: Tensor
    kin: Tensor
    target_rot: Tensor
    target_vel: Tensor
    length: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))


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
        base = mujoco.MjModel.from_xml_string(character.mjcf)
        if abs(base.opt.timestep * self.cfg.substeps * reference.fps - 1.0) > 1e-6:
            raise ValueError("physics step x substeps must equal the reference frame time")
        self.model = base
        self.models = [copy.copy(base) for _ in range(n)]
        self.data = mujoco.MjData(base)
        self.kin = kinematics or Kinematics(character)
        self.maths = maths or StepMaths(self.kin, config.alpha, config.target_velocity, config.compile)
        self.layout = self.kin.layout
        self.nstate = mujoco.mj_stateSize(base, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.ncontrol = base.nv
        self.state = np.zeros((n, self.nstate))
        self._out = np.zeros((n, self.cfg.substeps, self.nstate))
        self._sensor = np.zeros((n, self.cfg.substeps, 0))
        self._control = np.zeros((n, self.cfg.substeps, self.ncontrol))
        self._kd_dof = np.asarray(base.dof_damping, dtype=np.float64).copy()  # kd per dof
        self.gen = torch.Generator().manual_seed(seed)
        self.lift = _reference_lift(base, self.kin, reference) if lift is None else lift
        self.clip = torch.zeros(n, dtype=torch.long)
        self.t = torch.zeros(n, dtype=torch.long)
        self.done = self.fell = self.timed_out = torch.zeros(n, dtype=torch.bool)  # of the last step
        self.sim: BodyState | None = None
        self._kin_now: BodyState | None = None  # the reference at each character's current frame
        cap = (self.cfg.max_frames or 512) + 1
        b, j = character.num_bodies, character.num_joints
        self.slots = _Slots(
            sim=torch.zeros(n, cap, b, 13), kin=torch.zeros(n, cap, b, 13),
            target_rot=torch.zeros(n, cap, j, 4), target_vel=torch.zeros(n, cap, j, 3),
            length=torch.zeros(n, dtype=torch.long),
        )
        self.reset(torch.arange(n))

    # -- set-up ------------------------------------------------------------------------------
    def sample_starts(self, count: int) -> tuple[Tensor, Tensor]:
        """Random ``(clip, frame)`` starts, clips drawn by weight, frames uniform. ``[count]`` each."""
        ref = self.ref
        clip = torch.multinomial(ref.weights, count, replacement=True, generator=self.gen)
        last = torch.where(ref.cyclic[clip], ref.clip_len[clip], (ref.clip_len[clip] - 1).clamp(min=1))
        frame = (torch.rand(count, generator=self.gen) * last).long()
        return clip, frame

    def reset(self, idx: Tensor) -> None:
        """Put characters ``idx`` at random reference starts, lifted clear of the floor."""
        if idx.numel() == 0:
            return
        clip, frame = self.sample_starts(idx.numel())
        self.place(idx, clip, frame)

    def place(self, idx: Tensor, clip: Tensor, frame: Tensor) -> None:
        """Put characters ``idx`` in the reference pose of ``(clip, frame)``, lifted clear of the floor."""
        kin, jrot, jvel = self.ref.lookup(clip, frame)
        row, _ = self.ref.frame_index(clip, frame)
        root = kin[:, 0].map(torch.Tensor.double)
        root.pos[:, 2] += self.lift[row].double()
        qpos, qvel = self.kin.joint_coordinates(root, jrot.double(), jvel.double())
        ids = idx.numpy()
        self.state[ids, 0] = 0.0
        self.state[ids, 1 : 1 + self.layout.nq] = qpos.numpy()
        self.state[ids, 1 + self.layout.nq : 1 + self.layout.nq + self.layout.nv] = qvel.numpy()
        self.clip[idx] = clip
        self.t[idx] = frame
        self.slots.length[idx] = 0
        # Compiled, reading every character's state costs less than reading a few eagerly.
        self.sim = self.read_state() if self.sim is None or self.cfg.compile else self._merge_state(idx)
        if self._kin_now is None:
            self._kin_now = self.ref.lookup(self.clip, self.t)[0]
        else:
            for name in ("pos", "vel", "rot", "ang"):
                getattr(self._kin_now, name)[idx] = getattr(kin, name)

    def read_state(self) -> BodyState:
        nq, nv = self.layout.nq, self.layout.nv
        qpos = torch.from_numpy(self.state[:, 1 : 1 + nq])
        qvel = torch.from_numpy(self.state[:, 1 + nq : 1 + nq + nv])
        return self.maths.read(qpos, qvel)

    def _merge_state(self, idx: Tensor) -> BodyState:
        nq, nv = self.layout.nq, self.layout.nv
        qpos = torch.from_numpy(self.state[idx.numpy(), 1 : 1 + nq])
        qvel = torch.from_numpy(self.state[idx.numpy(), 1 + nq : 1 + nq + nv])
        fresh = self.kin.body_states(qpos, qvel).map(lambda t: t.float())
        for name in ("pos", "vel", "rot", "ang"):
            getattr(self.sim, name)[idx] = getattr(fresh, name)
        return self.sim

    # -- stepping ----------------------------------------------------------------------------
    def kinematic(self, offset: int = 0) -> tuple[BodyState, Tensor, Tensor]:
        """Reference at each character's time plus ``offset`` frames: ``(K [N, B], rot, vel)``."""
        return self.ref.lookup(self.clip, self.t + offset)

    @torch.no_grad()
    def step(self, policy: Policy = zero_policy,
             after_physics: Callable[[BodyState, BodyState], None] | None = None) -> list[Episode]:
        """One control step for every character; returns the episodes that finished.

        ``after_physics(S_{t+1}, K_{t+1})``, if given, sees the new states before finished
        characters are reset (a reward, say); ``done``/``fell``/``timed_out`` then say who ended.
        """
        sim, kin_now = self.sim, self._kin_now
        kin_next, target_rot, target_vel = self.control(policy)
        self._record(sim, kin_now, target_rot, target_vel)
        self.advance()
        self._kin_now = kin_next
        if after_physics is not None:
            after_physics(self.sim, kin_next)
        return self._finish(kin_next)

    def control(self, policy: Policy) -> tuple[BodyState, Tensor, Tensor]:
        """Ask ``policy`` for offsets and set the PD targets they give (and the target velocities).

        Returns ``(K_next [N, B], target_rot [N, J, 4], target_vel [N, J, 3])``.
        """
        kin_next, k_rot, k_vel = self.kinematic(1)
        target_rot, target_vel, springs, dof_vel = self.maths.targets(policy(self.sim, kin_next), k_rot, k_vel)
        self._set_springs(springs, dof_vel)
        return kin_next, target_rot, target_vel

    def advance(self) -> BodyState:
        """Step the physics through one control step and read the new state ``S [N, B]``."""
        self.physics()
        self.t += 1
        self.sim = self.read_state()
        return self.sim

    def apply_targets(self, target_rot: Tensor, target_vel: Tensor) -> None:
        """Set given PD targets: ``target_rot [N, J, 4]`` (each joint in its parent body's frame),
        ``target_vel [N, J, 3]`` (child frame)."""
        springs, dof_vel = self.kin.joint_targets_to_q(target_rot.double(), target_vel.double())
        self._set_springs(springs, dof_vel)

    def _set_springs(self, springs: Tensor, dof_vel: Tensor) -> None:
        """``springs [N, nq - 7]`` into each model's ``qpos_spring``; ``kd * dof_vel`` as forces."""
        springs = springs.numpy()
        for i, m in enumerate(self.models):
            m.qpos_spring[7:] = springs[i]
        self._control[:, :, 6:] = (dof_vel.numpy() * self._kd_dof[6:])[:, None, :]

    def physics(self) -> None:
        """``substeps`` physics steps of every character, in MuJoCo's thread pool."""
        run_physics(None, self.models, [self.data], self.state, self._control, self._out, self._sensor, 1)
        self.state[:] = self._out[:, -1]

    def _record(self, sim: BodyState, kin: BodyState, target_rot: Tensor, target_vel: Tensor) -> None:
        s = self.slots
        rows = torch.arange(len(self.models))
        at = s.length
        s.sim[rows, at] = sim.flat()
        s.kin[rows, at] = kin.flat()
        s.target_rot[rows, at] = target_rot
        s.target_vel[rows, at] = target_vel
        s.length += 1

    def _finish(self, kin: BodyState) -> list[Episode]:
        """End episodes that are over, hand them out, and reset those characters."""
        cfg = self.cfg
        s = self.slots
        head = self.character.head
        fell = ((self.sim.pos[:, head, 2] - kin.pos[:, head, 2]).abs() > cfg.fall_height) & (
            s.length >= cfg.min_frames
        )
        ref = self.ref
        clip_end = ~ref.cyclic[self.clip] & (self.t >= ref.clip_len[self.clip] - 1)
        capped = (s.length >= cfg.max_frames) if cfg.max_frames else torch.zeros_like(fell)
        diverged = ~torch.isfinite(self.sim.pos).all(-1).all(-1)
        done = fell | clip_end | capped | diverged
        # Who ended this step: ``fell`` (or diverged) is a failure, ``timed_out`` the clip or cap.
        self.done, self.fell, self.timed_out = done, fell | diverged, (clip_end | capped) & ~(fell | diverged)
        idx = torch.nonzero(done).flatten()
        episodes = []
        for i in idx.tolist():
            n = int(s.length[i])
            # Close the episode with its final state (targets unused).
            s.sim[i, n] = self.sim[i].flat()
            s.kin[i, n] = kin[i].flat()
            s.target_rot[i, n] = s.target_rot[i, n - 1]
            s.target_vel[i, n] = s.target_vel[i, n - 1]
            episodes.append(Episode(
                sim=BodyState.from_flat(s.sim[i, : n + 1].clone()),
                kin=BodyState.from_flat(s.kin[i, : n + 1].clone()),
                target_rot=s.target_rot[i, : n + 1].clone(),
                target_vel=s.target_vel[i, : n + 1].clone(),
                clip=int(self.clip[i]), fell=bool(fell[i]),
            ))
        self.reset(idx)
        return episodes


class Gym:
    """``config.characters`` characters in ``config.threads`` shards, each stepped by its own thread
    (MuJoCo releases the GIL while it steps, so one shard's physics runs while another's Python
    does its bookkeeping). ``step(policy)`` steps all of them and returns the finished episodes.
    """

    def __init__(self, character: Character, reference: Reference, config: GymConfig | None = None):
        self.character = character
        self.ref = reference
        self.cfg = cfg = config or GymConfig()
        k = max(1, min(cfg.threads, cfg.characters))
        sizes = [cfg.characters // k + (1 if i < cfg.characters % k else 0) for i in range(k)]
        first = GymShard(character, reference, cfg, sizes[0], cfg.seed * 1000)
        self.shards = [first] + [GymShard(character, reference, cfg, n, cfg.seed * 1000 + i, first.lift, first.kin,
                                          first.maths) for i, n in enumerate(sizes[1:], start=1)]
        if cfg.compile:
            # Compile now, in this thread, not in the first steps (maybe beside other compiling threads).
            j = character.num_joints
            for shard in self.shards:
                n = len(shard.models)
                shard.read_state()
                shard.maths.targets(torch.zeros(n, j, 3), shard.kinematic(1)[1], torch.zeros(n, j, 3))
        self.executor = ThreadPoolExecutor(max_workers=k) if k > 1 else None

    @property
    def num_characters(self) -> int:
        return self.cfg.characters

    def step(self, policy: Policy = zero_policy, steps: int = 1) -> list[Episode]:
        """``steps`` control steps of every character; the episodes that finished, shard by shard.

        Shards run freely through their ``steps`` (no lockstep), so that one shard's Python work
        overlaps another's physics.
        """
        if self.executor is None:
            return _run_shard(self.shards[0], policy, steps)
        futures = [self.executor.submit(_run_shard, s, policy, steps) for s in self.shards]
        return [ep for f in futures for ep in f.result()]

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True)


class StepMaths:
    """The per-step tensor maths of a shard, optionally compiled (shared by all shards of a gym).

    ``read(qpos, qvel) -> BodyState`` (float32) and ``targets(offsets, k_rot, k_vel) ->
    (target_rot, target_vel, springs, dof_vel)`` (PD targets and their joint-coordinate form).
    """

    def __init__(self, kin: Kinematics, alpha: float, target_velocity: bool, compile: bool):
        self.kin = kin
        self.alpha = alpha
        self.target_velocity = target_velocity
        self.read = torch.compile(self._read, dynamic=False) if compile else self._read
        self.targets = torch.compile(self._targets, dynamic=False) if compile else self._targets

    def _read(self, qpos: Tensor, qvel: Tensor) -> BodyState:
        return self.kin.body_states(qpos, qvel).map(lambda t: t.float())

    def _targets(self, offsets: Tensor, k_rot: Tensor, k_vel: Tensor):
        c = self.kin.character
        offsets = mask_hinges(offsets.float(), c.hinge_axes[1:], c.hinge_mask)
        target_rot = pd_targets(offsets, k_rot, self.alpha)
        target_vel = k_vel if self.target_velocity else torch.zeros_like(k_vel)
        springs, dof_vel = self.kin.joint_targets_to_q(target_rot.double(), target_vel.double())
        return target_rot, target_vel, springs, dof_vel


def _run_shard(shard: GymShard, policy: Policy, steps: int) -> list[Episode]:
    out: list[Episode] = []
    for _ in range(steps):
        out += shard.step(policy)
    return out


def _reference_lift(model: mujoco.MjModel, kin: Kinematics, ref: Reference) -> Tensor:
    """``[F]`` height to add to each reference frame so that no geom is below the floor."""
    data = mujoco.MjData(model)
    geoms = np.nonzero(model.geom_bodyid > 0)[0]
    qpos, _ = kin.joint_coordinates(ref.state[:, 0], ref.joint_rot.double(), ref.joint_vel.double())
    lift = np.zeros(ref.num_frames)
    for f in range(ref.num_frames):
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


