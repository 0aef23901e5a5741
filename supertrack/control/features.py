"""The feature database of a motion-matching controller (paper §4.3; Clavet 2016, Holden et al.
2020): for every frame of a locomotion database, where the feet are and how they move, how the
hips move, and where the character will stand and face 20, 40 and 60 frames on, all in the
character's ground frame at that frame; each group scaled by its spread and weighted, so that a
query built the same way from the character now and the player's desired trajectory is matched by
the nearest row.

The ground frame of a frame: its origin the hips' point on the ground (``z = 0``), its x axis the
facing direction, the horizontal perpendicular of the hip line (``(left hip - right hip) x up``),
its z axis up. Features, 27 in all:

- ``foot_pos`` (6): each foot's position;
- ``foot_vel`` (6): each foot's velocity (central differences);
- ``hip_vel`` (3): the hips' velocity;
- ``traj_pos`` (6): the ground frame's origin 20, 40 and 60 frames on (x, y);
- ``traj_dir`` (6): its facing direction then (x, y).

A frame is matchable when its clip holds 60 frames after it (clips are taken as one-shot takes, as
LaFAN1's are: a cyclic clip's wrap is not followed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from supertrack.errors import SupertrackError
from supertrack.mocap.skeleton import Clip, forward_kinematics

FUTURE = (20, 40, 60)  # frames ahead of the trajectory samples
GROUPS = {"foot_pos": 6, "foot_vel": 6, "hip_vel": 3, "traj_pos": 6, "traj_dir": 6}


@dataclass
class MatchConfig:
    """Which joints are the hips and feet, and each feature group's weight."""

    hips: str = "Hips"
    left_hip: str = "LeftUpLeg"
    right_hip: str = "RightUpLeg"
    left_foot: str = "LeftFoot"
    right_foot: str = "RightFoot"
    weights: dict[str, float] = field(default_factory=lambda: {"foot_pos": 0.75, "foot_vel": 1.0, "hip_vel": 1.0,
                                                                "traj_pos": 1.0, "traj_dir": 1.5})


def ground_frames(pos_w: Tensor, hips: int, left_hip: int, right_hip: int) -> tuple[Tensor, Tensor]:
    """``(origin [F, 3], facing [F, 2])`` of world joint positions ``pos_w [F, J, 3]`` (Z up): the
    hips on the ground, and the horizontal unit facing direction (see the module docstring)."""
    origin = pos_w[:, hips].clone()
    origin[:, 2] = 0.0
    across = pos_w[:, left_hip] - pos_w[:, right_hip]
    facing = torch.stack((across[:, 1], -across[:, 0]), dim=-1)  # (across x up), horizontal
    return origin, facing / facing.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def to_ground(v_w: Tensor, facing: Tensor) -> Tensor:
    """World vectors ``[..., 3]`` (or ``[..., 2]``) in the ground frame of ``facing [..., 2]``."""
    c, s = facing[..., 0], facing[..., 1]
    x, y = v_w[..., 0], v_w[..., 1]
    out = [c * x + s * y, -s * x + c * y]
    return torch.stack(out + ([v_w[..., 2]] if v_w.shape[-1] == 3 else []), dim=-1)


def from_ground(v: Tensor, facing: Tensor) -> Tensor:
    """Ground-frame vectors ``[..., 3]`` (or ``[..., 2]``) in the world: the inverse of :func:`to_ground`."""
    return to_ground(v, facing * torch.tensor([1.0, -1.0], dtype=facing.dtype))


def clip_features(clip: Clip, cfg: MatchConfig) -> tuple[Tensor, Tensor]:
    """``(features [F, 27], matchable [F] bool)`` of every frame of ``clip``, unscaled."""
    skel = clip.skeleton
    try:
        hips, lh, rh, lf, rf = (skel.index(n) for n in (cfg.hips, cfg.left_hip, cfg.right_hip, cfg.left_foot,
                                                         cfg.right_foot))
    except ValueError as e:
        raise SupertrackError(f"{clip.name}: motion matching needs the hips and feet joints ({cfg.hips}, "
                              f"{cfg.left_hip}, {cfg.right_hip}, {cfg.left_foot}, {cfg.right_foot}): {e}") from None
    pos_w, _ = forward_kinematics(skel, clip.root_pos.double(), clip.rot_l.double())  # [F, J, 3]
    n = pos_w.shape[0]
    origin, facing = ground_frames(pos_w, hips, lh, rh)
    f = torch.arange(n)
    ahead = [(f + k).clamp(max=n - 1) for k in FUTURE]
    before, after = (f - 1).clamp(min=0), (f + 1).clamp(max=n - 1)
    dt = (after - before).clamp(min=1).double() / clip.fps
    feet = pos_w[:, [lf, rf]]  # [F, 2, 3]
    foot_pos = to_ground(feet - origin[:, None], facing[:, None])
    foot_vel = to_ground((feet[after] - feet[before]) / dt[:, None, None], facing[:, None])
    hip_vel = to_ground((pos_w[after, hips] - pos_w[before, hips]) / dt[:, None], facing)
    traj_pos = torch.stack([to_ground((origin[a] - origin)[:, :2], facing) for a in ahead], dim=1)
    traj_dir = torch.stack([to_ground(facing[a], facing) for a in ahead], dim=1)
    feats = torch.cat([foot_pos.flatten(1), foot_vel.flatten(1), hip_vel, traj_pos.flatten(1),
                       traj_dir.flatten(1)], dim=1)
    matchable = f + max(FUTURE) < n
    return feats.float(), matchable


@dataclass
class MatchDatabase:
    """Every matchable frame of some clips: ``features [R, 27]`` scaled (see :meth:`scale`), and which
    clip and frame each row is; ``mean``/``scale`` ``[27]`` turn a raw query into a scaled one."""

    features: Tensor
    clip: Tensor
    frame: Tensor
    mean: Tensor
    scale: Tensor

    @staticmethod
    def build(clips: list[Clip], cfg: MatchConfig | None = None) -> MatchDatabase:
        cfg = cfg or MatchConfig()
        raw, clip_ids, frames = [], [], []
        for c, clip in enumerate(clips):
            feats, ok = clip_features(clip, cfg)
            raw.append(feats[ok])
            frames.append(torch.nonzero(ok).flatten())
            clip_ids.append(torch.full((int(ok.sum()),), c))
        x = torch.cat(raw)
        if len(x) == 0:
            raise SupertrackError("motion matching: no clip holds 60 frames to match")
        mean = x.mean(0)
        scale = torch.empty_like(mean)
        at = 0
        for name, width in GROUPS.items():  # one spread per group, so a group's dims stay comparable
            spread = x[:, at:at + width].std(0).mean().clamp_min(1e-3)  # m, m/s: a group that never varies stays ~0
            scale[at:at + width] = cfg.weights[name] / spread
            at += width
        return MatchDatabase((x - mean) * scale, torch.cat(clip_ids), torch.cat(frames), mean, scale)

    def __post_init__(self) -> None:
        self._norms = self.features.square().sum(-1)  # [R]: |f|^2, for the search's one matrix-vector product

    def search(self, query: Tensor) -> tuple[int, int, float]:
        """The best row for a raw query ``[27]``: ``(clip, frame, cost)``, cost the squared distance of
        the scaled features, by brute force as ``|f|^2 - 2 f.q + |q|^2`` (one matrix-vector product)."""
        q = (query.float() - self.mean) * self.scale
        cost = torch.addmv(self._norms, self.features, q, alpha=-2.0)  # without |q|^2: the same argmin
        best = int(cost.argmin())
        return int(self.clip[best]), int(self.frame[best]), max(0.0, float(cost[best] + q.square().sum()))
