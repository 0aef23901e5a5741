"""The maths of one control step of the gym, top to bottom: PD targets, the state after physics and
who ended, and where a restarting character is put. Pure tensor functions (no MuJoCo), optionally
compiled; :class:`~supertrack.sim.shard.GymShard` calls them around MuJoCo's physics.

Per control step (METHOD.md §4):

1. :meth:`StepMaths.targets`: the policy's offsets plus the reference one frame on give the PD
   targets T_t (hinges masked to their axis), in joint coordinates for MuJoCo's springs, and the
   frame's record row (S_t, K_t, T_t);
2. MuJoCo steps the physics (``substeps`` at 240 Hz);
3. :meth:`StepMaths.advance`: the new state S_{t+1} from ``qpos``/``qvel``, the reference at
   ``t + 1`` for the next step, and the episode ends (:func:`end_hits`, the evaluation's rule:
   :func:`has_fallen`, on rough ground :func:`drift_hits`, :func:`has_diverged`; the clip's end, the
   length cap);
4. :meth:`StepMaths.place`: for the characters that restart, a reference pose lifted clear of the
   floor, as MuJoCo state and as body states.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from supertrack.character.kinematics import Kinematics
from supertrack.character.reference import KinematicFrame, Reference
from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_angle
from supertrack.math.targets import ALPHA, TARGETS, masked_pd_targets
from supertrack.sim.boxes import BoxConfig
from supertrack.sim.terrain import Ground, TerrainConfig
from supertrack.state import BodyState, FrameLayout

START_POOL = 1024  # random starts a shard draws and places at a time
FALL_MEMORIES = ("all", "uniform")  # GymConfig.fall_memory: whose falls the starts before falls follow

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
    drift_m: float = 1.0  # where the drift counts (sees_drift), the root this far (m) from the reference's ends it:
    drift_rad: float = math.pi / 2  # strayed (§4.2); or turned this far from it (rad): turned
    # Both inf: no drift end. Rough-trained so on walk, 2 seeds against 2, interleaved: survival at 60 s on flat
    # ground 0.00-0.03 against 0.41, and worse tracking (docs/results.md), so the paper's bounds stay.
    # The roots' drift of §4.2 on flat ground too: the policy sees the simulated root's world offset and turn
    # from the reference's, learns the rpos/rrot losses, and episodes end beyond drift_m or drift_rad. Without
    # it, flat ground's policy tracks the pose in its own frame and wanders off the mocap's path (viz/ghost.py).
    drift_on_flat: bool = False
    # And on rough ground (the paper's, on by default); off, the policy there sees the heights above the ground
    # but not the drift, learns no rpos/rrot, and episodes end by falls only, as on flat ground. Off, LaFAN1 walk4's
    # rough-trained policies stayed up on flat ground (0.94-0.97 at 60 s against 0.03-0.09) and fell less on 5 cm,
    # but wandered off the mocap's place (docs/results.md, 2 seeds against 2). Folders saved before this setting
    # have no key for it and load with the default, so flipping it needs them read as on first.
    drift_on_rough: bool = True
    alpha: float = ALPHA  # rad, offset scale
    targets: str = "offset"  # the policy's output: "offset" from the mocap's rotation, or "absolute" (§6)
    target_velocity: bool = True  # feed the reference joint velocities as PD target velocities
    compile: bool = False  # torch.compile the step's maths (StepMaths: faster steps, ~1 min to start)
    seed: int = 0
    # Starts biased towards recent falls: this share of the restarts begins within fall_starts_s seconds
    # before one of the shard's last falls (0: every start uniform over the clips, the paper's). 0.5 on
    # backflip, 3 seeds against 3, interleaved: behind at 10 and 15 minutes (docs/results.md), so off.
    fall_starts: float = 0.0
    fall_starts_s: float = 1.0
    # Whose falls those starts are before: "all", every episode's, which feeds on itself (a spot no start
    # survives refills the memory from the starts before it: on LaFAN1, obstacles1 held 2/3 of it); or
    # "uniform", only those of episodes that began at a uniform start (the falls an evaluation sees). On
    # all of LaFAN1 "uniform" was no better per take in one run against runs of another stretch of
    # the day (docs/results.md): an anecdote, not an A/B, so the default stays the rule measured before.
    fall_memory: str = "all"
    terrain: TerrainConfig = field(default_factory=TerrainConfig)  # the ground (flat by default; paper §4.2)
    boxes: BoxConfig = field(default_factory=BoxConfig)  # boxes thrown at each character (none by default; §5.1.7)


def with_world(cfg: GymConfig, terrain: dict | None = None, boxes: dict | None = None) -> GymConfig:
    """``cfg`` with some of its ground's and boxes' settings changed (``{"amplitude": 0.1}``, say;
    the rest as they are), checked."""
    out = dataclasses.replace(cfg, terrain=dataclasses.replace(cfg.terrain, **(terrain or {})),
                              boxes=dataclasses.replace(cfg.boxes, **(boxes or {})))
    check_gym(out)
    return out


def for_watching(cfg: GymConfig) -> GymConfig:
    """The gym settings of a shard that is evaluated or watched rather than trained in: episodes
    uncapped, the maths eager, every start uniform (no starts before falls)."""
    return dataclasses.replace(cfg, max_frames=0, compile=False, fall_starts=0.0)


def check_gym(cfg: GymConfig) -> None:
    """Refuse gym settings with no meaning, naming the setting."""
    if cfg.targets not in TARGETS:
        raise SupertrackError(f"gym.targets={cfg.targets!r}: one of {list(TARGETS)}")
    if not 0.0 <= cfg.fall_starts <= 1.0:
        raise SupertrackError(f"gym.fall_starts={cfg.fall_starts!r}: a share of the starts, from 0 to 1")
    if cfg.fall_memory not in FALL_MEMORIES:
        raise SupertrackError(f"gym.fall_memory={cfg.fall_memory!r}: one of {list(FALL_MEMORIES)}")
    if cfg.fall_starts_s < 0.0:
        raise SupertrackError(f"gym.fall_starts_s={cfg.fall_starts_s!r}: seconds before a fall, 0 or more")
    try:
        cfg.terrain.validate()
        cfg.boxes.validate()
    except ValueError as e:
        raise SupertrackError(f"gym.{e}") from None


def has_fallen(sim_pos: Tensor, ref_head_z: Tensor, head: int, length: Tensor, cfg: GymConfig) -> Tensor:
    """The fall rule, written once for the gym and the evaluation (METHOD.md §5): the head's height
    off the tracked reference's by more than ``cfg.fall_height`` m, once the episode is
    ``cfg.min_frames`` frames long. ``sim_pos [N, B, 3]``, ``ref_head_z [N]``, ``length [N]`` -> ``[N]``."""
    return ((sim_pos[:, head, 2] - ref_head_z).abs() > cfg.fall_height) & (length >= cfg.min_frames)


def sees_drift(cfg: GymConfig) -> bool:
    """Whether the roots' drift (paper §4.2) is seen by the policy, learnt and ends episodes: on rough
    ground with ``cfg.drift_on_rough`` (the default), on flat ground with ``cfg.drift_on_flat``."""
    return cfg.drift_on_rough if cfg.terrain.kind != "flat" else cfg.drift_on_flat


def policy_ground(cfg: GymConfig) -> Ground | None:
    """The ground the policy is built with: the terrain's on rough ground, flat ground's (height 0
    everywhere) with ``drift_on_flat``, none otherwise (heights are world z, no drift inputs). Whether it
    also sees the drift is :func:`sees_drift`'s."""
    return Ground.seen(cfg.terrain) if cfg.terrain.kind != "flat" or cfg.drift_on_flat else None


def root_offset(sim: BodyState, ref: BodyState) -> tuple[Tensor, Tensor]:
    """How far the simulated root is from the reference's: the metres between them, and the angle of the
    rotation from one to the other (radians). ``sim``, ``ref``: ``[N, B]`` -> two ``[N]``."""
    return (sim.pos[:, 0] - ref.pos[:, 0]).norm(dim=-1), quat_angle(sim.rot[:, 0], ref.rot[:, 0])


def drift_hits(sim: BodyState, ref: BodyState, length: Tensor, cfg: GymConfig) -> tuple[Tensor, Tensor]:
    """Where the drift counts (:func:`sees_drift`), ``(strayed, turned)``: the simulated root more than
    ``cfg.drift_m`` from the tracked reference's, and turned more than ``cfg.drift_rad`` from it, once the
    episode is ``cfg.min_frames`` long (on rough ground the reference's ground is then no longer the
    character's); never otherwise. ``sim``, ``ref``: ``[N, B]`` -> two ``[N]``."""
    if not sees_drift(cfg):
        never = torch.zeros(sim.pos.shape[0], dtype=torch.bool, device=sim.pos.device)
        return never, never
    old = length >= cfg.min_frames
    off_m, off_rad = root_offset(sim, ref)
    return (off_m > cfg.drift_m) & old, (off_rad > cfg.drift_rad) & old


def has_diverged(sim_pos: Tensor) -> Tensor:
    """Characters whose simulated state holds a non-finite number. ``[N, B, 3] -> [N]``."""
    return ~torch.isfinite(sim_pos).all(-1).all(-1)


END_CAUSES = ("fell", "strayed", "turned", "diverged")  # failure_cause's codes 1 to 4 (0: the episode goes on)


def end_hits(sim: BodyState, kin_next: BodyState, head: int, length: Tensor, cfg: GymConfig) -> tuple[Tensor, ...]:
    """The evaluation's (and the gym's) rule for the end of an episode, one ``[N]`` mask per cause of
    :data:`END_CAUSES`, in its order: fallen (against the reference it tracked, ``kin_next [N, B]``),
    strayed off the reference's place and turned off its heading (:func:`drift_hits`: rough ground, or
    ``drift_on_flat``), diverged."""
    return (has_fallen(sim.pos, kin_next.pos[:, head, 2], head, length, cfg), *drift_hits(sim, kin_next, length, cfg),
            has_diverged(sim.pos))


def failure_cause(sim: BodyState, kin_next: BodyState, head: int, length: Tensor, cfg: GymConfig) -> Tensor:
    """Why each episode ends: 0 where it goes on, else 1 + the index in :data:`END_CAUSES` of the first
    of :func:`end_hits` that holds. ``-> [N]`` long."""
    hits = torch.stack(end_hits(sim, kin_next, head, length, cfg))  # [causes, N]
    return torch.where(hits.any(dim=0), hits.long().argmax(dim=0) + 1, 0)  # argmax: the first that holds


def has_failed(sim: BodyState, kin_next: BodyState, head: int, length: Tensor, cfg: GymConfig) -> Tensor:
    """The evaluation's end of an episode, as the gym's (:func:`end_hits`, any cause). ``-> [N]``."""
    return torch.stack(end_hits(sim, kin_next, head, length, cfg)).any(dim=0)


def start_end(clip_len: Tensor, cyclic: Tensor) -> Tensor:
    """The end (exclusive) of the frames a start may take in each clip: a cyclic clip's whole length,
    a clip that plays once a frame short of its last (``[N]`` each)."""
    return torch.where(cyclic, clip_len, (clip_len - 1).clamp(min=1))


def frames_before(clip: Tensor, frame: Tensor, back: Tensor, clip_len: Tensor, cyclic: Tensor) -> Tensor:
    """Start frames ``back`` frames before ``(clip, frame)`` (``[N]`` each), inside the range that a
    start may take (:func:`start_end`): a cyclic clip's frames wrap, a clip that plays once stops at
    its first frame and ends a frame short of its last, as uniform starts do."""
    end, f = start_end(clip_len[clip], cyclic[clip]), frame - back
    return torch.where(cyclic[clip], f.remainder(end), torch.minimum(f.clamp(min=0), end - 1))


@dataclass
class Targets:
    """What :meth:`StepMaths.targets` gives: the PD targets ``rot [N, J, 4]`` (each joint in its
    parent's frame) and ``vel [N, J, 3]`` (child frame), MuJoCo's ``springs [N, nq - 7]`` and
    ``dof_vel [N, nv - 6]`` for them, and the frame's packed record ``row [N, width]``."""

    rot: Tensor
    vel: Tensor
    springs: Tensor
    dof_vel: Tensor
    row: Tensor


@dataclass
class Ends:
    """Who ended at a step, each ``[N]`` bool: ``done`` (any end), ``fallen`` (the fall rule),
    ``failed`` (fallen or diverged), ``timed_out`` (the clip's end or the length cap, not failed)."""

    done: Tensor
    fallen: Tensor
    failed: Tensor
    timed_out: Tensor

    @staticmethod
    def none(n: int) -> Ends:
        no = torch.zeros(n, dtype=torch.bool)
        return Ends(no, no, no, no)


@dataclass
class Advanced:
    """What :meth:`StepMaths.advance` gives: the state after physics ``sim [N, B]``, the reference at
    ``t + 1`` (what the next control step tracks) and who ended."""

    sim: BodyState
    next: KinematicFrame
    ends: Ends


@dataclass
class Placement:
    """What :meth:`StepMaths.place` gives for restarting characters: MuJoCo's ``qpos [N, nq]``,
    ``qvel [N, nv]`` of a reference pose lifted clear of the floor, the same as body states ``sim``,
    the reference there (``kin``) and one frame on (``next``)."""

    qpos: Tensor
    qvel: Tensor
    sim: BodyState
    kin: BodyState
    next: KinematicFrame

    def __getitem__(self, rows) -> Placement:
        """Rows ``rows`` (views) of every tensor."""
        return Placement(self.qpos[rows], self.qvel[rows], self.sim[rows], self.kin[rows], self.next[rows])

    @staticmethod
    def cat(parts: list[Placement]) -> Placement:
        return Placement(torch.cat([p.qpos for p in parts]), torch.cat([p.qvel for p in parts]),
                         BodyState.cat([p.sim for p in parts]), BodyState.cat([p.kin for p in parts]),
                         KinematicFrame.cat([p.next for p in parts]))


class StepMaths:
    """The per-step tensor maths of a shard, optionally compiled (shared by all shards of a gym):
    :meth:`targets`, :meth:`advance` and :meth:`place`, in the order a step uses them.

    All three run without autograd (the gym never needs gradients), so that they are compiled once,
    whether called from a step or from set-up code. Compiled, ``place`` runs in blocks of
    ``START_POOL`` characters (padded): one fixed-shape call places a shard's whole pool of starts.
    """

    def __init__(self, kin: Kinematics, ref: Reference, lift: Tensor, cfg: GymConfig):
        check_gym(cfg)
        self.kin = kin
        self.ref = ref
        self.lift = lift  # [F] height that lifts each reference frame clear of the floor
        self.cfg = cfg
        self.ground = Ground.of(cfg.terrain)  # the ground under the reference (None: flat)
        self.frame_layout = FrameLayout(kin.character.num_bodies, kin.character.num_joints)
        self.compiled = compile = cfg.compile
        wrap = (lambda f: torch.no_grad()(torch.compile(f, dynamic=False))) if compile else torch.no_grad()
        self.targets = wrap(self._targets)
        self.advance = wrap(self._advance)
        self._place_fn = wrap(self._place)

    def _targets(self, offsets: Tensor, nxt: KinematicFrame, sim: BodyState, kin: BodyState) -> Targets:
        """``targets(offsets [N, J, 3], K_next, S, K) -> Targets``: the PD targets of ``offsets`` on
        the reference one frame on, and the record row of ``(S, K, T)``."""
        c = self.kin.character
        target_rot = masked_pd_targets(offsets.float(), nxt.joint_rot, c.hinge_axes[1:], c.hinge_mask, self.cfg.alpha,
                                       self.cfg.targets == "absolute")
        target_vel = nxt.joint_vel if self.cfg.target_velocity else torch.zeros_like(nxt.joint_vel)
        springs, dof_vel = self.kin.joint_targets_to_q(target_rot.double(), target_vel.double())
        row = self.frame_layout.pack(sim, kin, target_rot, target_vel)
        return Targets(target_rot, target_vel, springs, dof_vel, row)

    def _read(self, qpos: Tensor, qvel: Tensor) -> BodyState:
        return self.kin.body_states(qpos, qvel).map(lambda t: t.float())

    def _advance(self, qpos: Tensor, qvel: Tensor, clip: Tensor, t: Tensor, tracked: BodyState,
                 length: Tensor) -> Advanced:
        """``advance(qpos, qvel, clip [N], t [N], tracked [N, B], length [N]) -> Advanced``: the state
        after physics at reference time ``t``, given the reference the step tracked and the episodes'
        lengths."""
        cfg, ref = self.cfg, self.ref
        sim = self._read(qpos, qvel)
        head = self.kin.character.head
        fell, strayed, turned, diverged = end_hits(sim, tracked, head, length, cfg)  # the evaluation's rule
        fallen = fell | strayed | turned  # the character's own end (a divergence is the simulation's)
        failed = fallen | diverged
        clip_end = ~ref.cyclic[clip] & (t >= ref.clip_len[clip] - 1)
        capped = (length >= cfg.max_frames) if cfg.max_frames else torch.zeros_like(fallen)
        timed_out = (clip_end | capped) & ~failed
        return Advanced(sim, self.on_ground(ref.lookup(clip, t + 1)), Ends(failed | timed_out, fallen, failed,
                                                                          timed_out))

    def on_ground(self, frame: KinematicFrame) -> KinematicFrame:
        """Reference frames (mocap of flat ground) raised onto the terrain: every body by the ground's
        height under the root, so that heights and falls measure against the ground below (paper
        §4.2). On flat ground, ``frame`` itself."""
        if self.ground is None:
            return frame
        rise = self.ground(frame.kin.pos[:, 0, :2].double()).float()  # [N]
        kin = frame.kin
        up = torch.zeros_like(kin.pos)
        up[..., 2] = rise[:, None]
        return KinematicFrame(BodyState(kin.pos + up, kin.vel, kin.rot, kin.ang), frame.joint_rot, frame.joint_vel)

    def _place(self, clip: Tensor, frame: Tensor) -> Placement:
        row, _ = self.ref.frame_index(clip, frame)
        return self.place_pose(self.ref.lookup(clip, frame), self.ref.lookup(clip, frame + 1), self.lift[row])

    def place_pose(self, here: KinematicFrame, nxt: KinematicFrame, lift: Tensor) -> Placement:
        """``place_pose(K, K_next, lift [N]) -> Placement``: the pose of given reference frames (a live
        controller's, say; as on flat ground), its root raised by ``lift`` (on terrain, from the ground
        under it: the shard then lifts it clear of the bumps); eager (no clip in it to compile for)."""
        here, nxt = self.on_ground(here), self.on_ground(nxt)
        root = here.kin[:, 0].map(torch.Tensor.double)
        root.pos[:, 2] += lift.double()
        qpos, qvel = self.kin.joint_coordinates(root, here.joint_rot.double(), here.joint_vel.double())
        return Placement(qpos, qvel, self._read(qpos, qvel), here.kin, nxt)

    def place(self, clip: Tensor, frame: Tensor) -> Placement:
        """``place(clip [N], frame [N]) -> Placement``: the reference pose of each ``(clip, frame)``."""
        if not self.compiled:
            return self._place(clip, frame)
        n, k = clip.numel(), START_POOL
        parts = []
        for a in range(0, n, k):
            rows = torch.arange(a, min(a + k, n))
            pad = torch.cat((rows, rows[:1].expand(k - rows.numel())))  # fixed shape: repeat the first row
            parts.append(self._place_fn(clip[pad], frame[pad])[: rows.numel()])
        return parts[0] if len(parts) == 1 else Placement.cat(parts)
