"""Skeletons and clips in the project's frame (Z up, metres, seconds, quaternions w-x-y-z).

A :class:`Skeleton` is a joint tree with rest offsets; a :class:`Clip` is a motion on it at a fixed
frame rate, stored as root translation plus per-joint local rotations. Readers (BVH, DeepMimic)
return their source axes; :func:`y_up_to_z_up` brings them into the project's frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from supertrack.math.quat import (
    quat_canonical,
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_slerp,
    quat_unroll,
)

DOF_TYPES = ("free", "ball", "hinge", "fixed")

# Rotation by +90 degrees about X: maps Y-up source axes onto the project's Z-up axes
# (x, y, z) -> (x, -z, y).
_Y_TO_Z = torch.tensor([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0], dtype=torch.float64)


@dataclass
class Skeleton:
    """A joint tree. Joints are in topological order (``parents[j] < j``), joint 0 is the root.

    Fields:
        names: joint names, ``[J]``.
        parents: parent index per joint, -1 for the root, ``[J]``.
        offsets: ``[J, 3]`` metres, joint position in its parent's frame at rest (root: 0).
        dofs: per joint one of ``DOF_TYPES`` ('free' for the root, 'ball', 'hinge', 'fixed').
        hinge_axes: ``[J, 3]`` unit axis in the joint's own frame (used where ``dofs[j] == 'hinge'``).
        end_sites: joint index -> ``[3]`` offset of the joint's end point (leaf bones), metres.
    """

    names: list[str]
    parents: list[int]
    offsets: Tensor
    dofs: list[str]
    hinge_axes: Tensor
    end_sites: dict[int, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.names)
        if len(self.parents) != n or self.offsets.shape != (n, 3) or len(self.dofs) != n:
            raise ValueError("skeleton fields disagree on the number of joints")
        for j, p in enumerate(self.parents):
            if (j == 0) != (p < 0) or p >= j:
                raise ValueError(f"joint {self.names[j]!r}: parents must be topologically ordered")
        for d in self.dofs:
            if d not in DOF_TYPES:
                raise ValueError(f"unknown dof type {d!r}; known: {list(DOF_TYPES)}")

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of joint ``name``; ``ValueError`` listing the known names otherwise."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"unknown joint {name!r}; known: {self.names}") from None

    def children(self, j: int) -> list[int]:
        return [k for k, p in enumerate(self.parents) if p == j]

    def rest_positions(self) -> Tensor:
        """World positions of the joints with every rotation at identity. ``[J, 3]``."""
        pos = torch.zeros_like(self.offsets)
        for j, p in enumerate(self.parents):
            if p >= 0:
                pos[j] = pos[p] + self.offsets[j]
        return pos


@dataclass
class Clip:
    """A motion on a skeleton, sampled at ``fps``.

    Fields:
        name: clip name (file stem unless given).
        skeleton: the skeleton it moves.
        root_pos: ``[F, 3]`` metres, world position of the root joint.
        rot_l: ``[F, J, 4]`` local joint rotations (root: world rotation), w-x-y-z.
        fps: frames per second of ``root_pos`` / ``rot_l``.
        cyclic: the clip loops (DeepMimic ``"Loop": "wrap"``).
        source: the file it came from; ``source_fps``: the file's frame rate; ``units``: length
            units detected or given for the file; ``up``: the file's up axis, detected.
    """

    name: str
    skeleton: Skeleton
    root_pos: Tensor
    rot_l: Tensor
    fps: float
    cyclic: bool = False
    source: str = ""
    source_fps: float = 0.0
    units: str = "m"
    up: str = "y"  # the file's up axis (the clip itself is always Z-up)

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last."""
        return (self.num_frames - 1) / self.fps


def y_up_to_z_up(skeleton: Skeleton, root_pos: Tensor, rot_l: Tensor):
    """Convert a Y-up skeleton and motion to Z-up.

    Offsets and positions are rotated by ``r`` (+90 degrees about X); every rotation is conjugated,
    ``q' = r q r^-1``, so that forward kinematics commutes with the change of axes.
    Shapes: ``root_pos [F, 3]``, ``rot_l [F, J, 4]``; returns ``(skeleton, root_pos, rot_l)``.
    """
    r = _Y_TO_Z.to(skeleton.offsets.dtype)
    skel = replace(
        skeleton,
        offsets=quat_rotate(r.expand(skeleton.num_joints, 4), skeleton.offsets),
        hinge_axes=quat_rotate(r.expand(skeleton.num_joints, 4), skeleton.hinge_axes),
        end_sites={j: quat_rotate(r, v) for j, v in skeleton.end_sites.items()},
    )
    r_b = r.to(rot_l.dtype).expand_as(rot_l)
    rot = quat_mul(quat_mul(r_b, rot_l), quat_conj(r_b))
    pos = quat_rotate(r.to(root_pos.dtype).expand(root_pos.shape[0], 4), root_pos)
    return skel, pos, rot


def forward_kinematics(skeleton: Skeleton, root_pos: Tensor, rot_l: Tensor) -> tuple[Tensor, Tensor]:
    """World joint positions and rotations.

    ``root_pos [..., 3]``, ``rot_l [..., J, 4]`` -> ``pos_w [..., J, 3]``, ``rot_w [..., J, 4]``.
    """
    pos_w = [root_pos]
    rot_w = [rot_l[..., 0, :]]
    offsets = skeleton.offsets.to(root_pos.dtype)
    for j in range(1, skeleton.num_joints):
        p = skeleton.parents[j]
        pos_w.append(pos_w[p] + quat_rotate(rot_w[p], offsets[j].expand_as(root_pos)))
        rot_w.append(quat_mul(rot_w[p], rot_l[..., j, :]))
    return torch.stack(pos_w, dim=-2), torch.stack(rot_w, dim=-2)


def reorder_joints(clip: Clip, names: list[str]) -> Clip:
    """``clip`` with its joints in the order ``names`` (the same joints, by name): its skeleton's
    fields and every frame's rotations permuted alike, the tree unchanged. BVH writes joints depth
    first, so a DeepMimic clip written to BVH and read back holds them in another order than
    DeepMimic's own files. ValueError if ``names`` are other joints, or put a child before its parent."""
    sk = clip.skeleton
    if sorted(names) != sorted(sk.names):
        raise ValueError(f"joints {sorted(set(names) ^ set(sk.names))} are in one skeleton and not the other")
    old = [sk.index(n) for n in names]  # [J] new index -> old index
    new_of = {o: j for j, o in enumerate(old)}
    parents = [-1 if sk.parents[o] < 0 else new_of[sk.parents[o]] for o in old]
    skel = Skeleton(list(names), parents, sk.offsets[old], [sk.dofs[o] for o in old], sk.hinge_axes[old],
                    {new_of[o]: v for o, v in sk.end_sites.items()})
    return replace(clip, skeleton=skel, rot_l=clip.rot_l[:, old])


def resample(clip: Clip, fps: float = 60.0) -> Clip:
    """Resample to ``fps``: linear interpolation of the root, slerp of every rotation.

    The new clip covers ``[0, duration]`` of the old one; its last frame is at or before the end.
    """
    if clip.num_frames < 2 or abs(clip.fps - fps) < 1e-9:
        return replace(clip, fps=fps)
    times = torch.arange(0.0, clip.duration + 1e-9, 1.0 / fps, dtype=torch.float64)
    return resample_at(clip, times * clip.fps, fps)


def resample_at(clip: Clip, frame_pos: Tensor, fps: float) -> Clip:
    """Sample ``clip`` at fractional frame indices ``frame_pos [N]`` and label the result ``fps``."""
    lo = frame_pos.floor().long().clamp(0, clip.num_frames - 1)
    hi = (lo + 1).clamp(max=clip.num_frames - 1)
    t = (frame_pos - lo.to(frame_pos.dtype)).clamp(0.0, 1.0)
    dtype = clip.root_pos.dtype
    root = clip.root_pos[lo] + (clip.root_pos[hi] - clip.root_pos[lo]) * t.to(dtype)[:, None]
    rot = quat_slerp(clip.rot_l[lo], clip.rot_l[hi], t.to(dtype)[:, None].expand(-1, clip.rot_l.shape[1]))
    return replace(clip, root_pos=root, rot_l=quat_unroll(rot, 0), fps=fps)


def make_seamless(clip: Clip) -> Clip:
    """Spread a cyclic clip's last-to-first mismatch over the cycle so that the loop is seamless.

    Afterwards every joint rotation (the root's included) and the root height of the last frame
    equal those of the first; only the root's horizontal travel remains, which looping carries on
    from cycle to cycle (heading is not carried: carrying it makes a walk curve).
    """
    if not clip.cyclic or clip.num_frames < 3:
        return clip
    f = clip.num_frames
    s = torch.linspace(0.0, 1.0, f, dtype=clip.rot_l.dtype)  # [F]
    # err takes the last frame to the first: first = err (x) last.
    err = quat_canonical(quat_mul(clip.rot_l[0], quat_conj(clip.rot_l[-1])))  # [J, 4]
    ident = torch.zeros_like(err)
    ident[..., 0] = 1.0
    corr = quat_slerp(ident.expand(f, -1, -1), err.expand(f, -1, -1), s[:, None].expand(f, err.shape[0]))
    rot = quat_normalize(quat_mul(corr, clip.rot_l))
    root = clip.root_pos.clone()
    root[:, 2] += s * (clip.root_pos[0, 2] - clip.root_pos[-1, 2])
    return replace(clip, root_pos=root, rot_l=quat_unroll(rot, 0))
