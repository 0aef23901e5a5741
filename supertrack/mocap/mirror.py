"""Mirrored clips: a take with left and right swapped, reflected across the world's x-z plane.

A mirrored take is motion of the same skeleton that the take's own policy never saw (a dance turned
the other way, a limp on the other leg), so ``#mirror`` after a data spec evaluates a policy on
unseen motion without new files, and trains on both sides when given beside the plain spec.

Forward kinematics of the mirrored clip puts joint ``j`` where the reflection puts joint ``σ(j)``
of the take: ``pos'_j = M_w pos_σ(j)``, with ``σ`` the left/right swap (from the joint names) and
``M_w`` the world reflection ``y -> -y``. That holds when the skeleton is left/right symmetric at
rest about one axis of its rest frame (``M_r o_j = o_σ(j)`` for every rest offset ``o``, with
``M_r`` the reflection of that axis), which :func:`mirror_map` finds and checks. Each local
rotation ``q_j`` becomes ``M_r q_σ(j) M_r``, and the root's world rotation ``M_w q_0 M_r``.
"""

from __future__ import annotations

import dataclasses
import re

import torch
from torch import Tensor

from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_mul
from supertrack.mocap.skeleton import Clip, Skeleton

WORLD_AXIS = 1  # the world reflection flips y: the plane x-z, which holds the up axis
_WORDS = (("Left", "Right"), ("left", "right"), ("LEFT", "RIGHT"))
_LETTER = re.compile(r"(?:^|(?<=[_.\s-]))([LlRr])(?=$|[_.\s-])")  # L_Hip, hip_l, Bip01 L Thigh
_PREFIX = re.compile(r"^[LR](?=[A-Z])|^[lr](?=[A-Za-z])")  # a side letter glued to a word
_SWAP = {"L": "R", "R": "L", "l": "r", "r": "l"}
TAG = "mirrored"  # the tag of a #mirror clip (DeepMimic's own files already carry the word 'mirror')


def _partner_names(name: str) -> list[str]:
    """Candidate names of ``name``'s other side, most specific first."""
    out = []
    for a, b in _WORDS:
        if a in name or b in name:
            out.append(name.replace(a, "\0").replace(b, a).replace("\0", b))
    if _LETTER.search(name):
        out.append(_LETTER.sub(lambda m: _SWAP[m[1]], name))
    if _PREFIX.match(name):  # CMU: lfemur / rfemur, LHipJoint / RHipJoint; DAZ: lThigh / rThigh
        out.append(_SWAP[name[0]] + name[1:])
    return out


def mirror_pairs(skeleton: Skeleton) -> list[int]:
    """``σ``: for each joint, the index of its other side (itself for a joint on the middle line),
    from the names (``Left``/``Right``, ``left_``/``right_``, ``L_``/``_R``, a glued side letter:
    ``lfemur``, ``LHipJoint``, ``rThigh``); a candidate counts only where the skeleton has that name.
    SupertrackError when no pair is found or the pairs do not keep the tree's shape."""
    names = skeleton.names
    index = {n: j for j, n in enumerate(names)}
    sigma = []
    for j, name in enumerate(names):
        sigma.append(next((index[c] for c in _partner_names(name) if c in index and index[c] != j), j))
    if all(s == j for j, s in enumerate(sigma)):
        raise SupertrackError(f"#mirror: no left/right joint pairs in the skeleton's names ({', '.join(names)}); "
                              "mirroring needs names like LeftArm/RightArm, left_hip/right_hip or L_Hip/R_Hip")
    for j, s in enumerate(sigma):
        if sigma[s] != j:
            raise SupertrackError(f"#mirror: joint {names[j]!r} pairs with {names[s]!r}, which pairs with "
                                  f"{names[sigma[s]]!r}")
        p, ps = skeleton.parents[j], skeleton.parents[s]
        if (p < 0) != (ps < 0) or (p >= 0 and sigma[p] != ps):
            raise SupertrackError(f"#mirror: {names[j]!r} and {names[s]!r} are a pair, but their parents "
                                  f"({names[p] if p >= 0 else 'none'}, {names[ps] if ps >= 0 else 'none'}) are not")
    return sigma


def reflect_quat(q: Tensor, axis: int) -> Tensor:
    """``M q M`` for the reflection ``M`` of ``axis``: the same rotation seen in the mirror, a proper
    rotation about ``-M u`` by the same angle. ``[..., 4]`` w-x-y-z -> ``[..., 4]``."""
    sign = torch.full((4,), -1.0, dtype=q.dtype, device=q.device)
    sign[0] = 1.0
    sign[1 + axis] = 1.0
    return q * sign


def mirror_map(skeleton: Skeleton, tolerance: float = 0.02) -> tuple[list[int], int]:
    """``(σ, rest axis)``: the left/right swap and the axis of the skeleton's rest frame about which it
    is symmetric, the one that best maps each rest offset onto its pair's. SupertrackError naming the
    worst joint when even that axis misses by more than ``tolerance`` metres plus 10% of the bone,
    when a pair's joints are of two kinds, or when a hinge's axis is not its pair's mirrored."""
    sigma = mirror_pairs(skeleton)
    offsets = skeleton.offsets.double()  # [J, 3]
    worst = []
    for axis in range(3):
        flip = torch.ones(3, dtype=torch.float64)  # [3] the reflection of this axis
        flip[axis] = -1.0
        apart = (offsets[sigma] * flip - offsets).norm(dim=-1)  # [J] m
        miss = apart - 0.1 * offsets.norm(dim=-1)  # [J] past the bone's allowance
        worst.append((float(miss.max()), int(miss.argmax()), axis, apart, flip))
    miss, joint, axis, apart, flip = min(worst, key=lambda w: w[0])
    if miss > tolerance:
        name, other = skeleton.names[joint], skeleton.names[sigma[joint]]
        raise SupertrackError(f"#mirror: the skeleton is not left/right symmetric at rest: joint {name!r} and "
                              f"{other!r} have offsets {skeleton.offsets[joint].tolist()} and "
                              f"{skeleton.offsets[sigma[joint]].tolist()}, {float(apart[joint]):.3f} m apart "
                              "after the best reflection")
    for j, dof in enumerate(skeleton.dofs):
        if dof != skeleton.dofs[sigma[j]]:
            raise SupertrackError(f"#mirror: {skeleton.names[j]!r} is a {dof} joint and its pair "
                                  f"{skeleton.names[sigma[j]]!r} a {skeleton.dofs[sigma[j]]} joint")
        if dof == "hinge":
            a, b = skeleton.hinge_axes[j].double(), skeleton.hinge_axes[sigma[j]].double() * flip
            if float(torch.cross(a, b, dim=0).norm()) > 1e-6:
                raise SupertrackError(f"#mirror: hinge {skeleton.names[j]!r} turns about {a.tolist()}, and its "
                                      f"pair {skeleton.names[sigma[j]]!r} about an axis whose mirror is not that")
    return sigma, axis


def mirror_clip(clip: Clip) -> Clip:
    """``clip`` with left and right swapped and reflected across the world's x-z plane, named
    ``name[mirror]``; see the module doc. Shapes are kept: ``root_pos [F, 3]``, ``rot_l [F, J, 4]``."""
    sigma, rest_axis = mirror_map(clip.skeleton)
    rot = reflect_quat(clip.rot_l[:, sigma], rest_axis)  # [F, J, 4] M_r q_σ(j) M_r
    if rest_axis != WORLD_AXIS:
        # M_w q M_r = (M_w M_r) (M_r q M_r); M_w M_r is a half turn about the third axis.
        third = 3 - rest_axis - WORLD_AXIS
        turn = torch.zeros_like(rot[:, 0])  # [F, 4]
        turn[:, 1 + third] = 1.0
        rot = torch.cat([quat_mul(turn, rot[:, 0])[:, None], rot[:, 1:]], dim=1)
    root_pos = clip.root_pos.clone()
    root_pos[:, WORLD_AXIS] = -root_pos[:, WORLD_AXIS]
    return dataclasses.replace(clip, name=f"{clip.name}[mirror]", root_pos=root_pos, rot_l=rot)
