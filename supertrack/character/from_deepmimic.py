"""The DeepMimic humanoid, from its ``humanoid3d_character.txt``: its own shapes and masses.

Bodies are the character's joints except the fixed ones (the wrists), whose shapes and masses are
added to their parent body. Spherical joints become ball joints with a cone limit (the largest of
the file's per-axis limits), revolute joints (knees, elbows) hinges about the file's local Z axis
with the file's range. Frames are converted from DeepMimic's Y-up to Z-up.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from supertrack.character.character import Character
from supertrack.character.mjcf import BodySpec, GainConfig, assemble
from supertrack.math.quat import quat_rotate
from supertrack.mocap.deepmimic import DeepMimicBody, DeepMimicCharacter
from supertrack.mocap.skeleton import _Y_TO_Z, Skeleton

HEAD_JOINT = "neck"


def _z_up(v: np.ndarray) -> np.ndarray:
    return quat_rotate(_Y_TO_Z, torch.tensor(v, dtype=torch.float64)).numpy()


def _geom(body: DeepMimicBody, offset: np.ndarray) -> dict[str, str]:
    """One DeepMimic body shape as an MJCF geom, ``offset`` (Z-up) added to its position."""
    pos = _z_up(body.attach) + offset
    fmt = lambda v: " ".join(f"{x:.6g}" for x in v)  # noqa: E731
    mass = f"{body.mass:.6g}"
    if body.shape == "sphere":
        return {"type": "sphere", "size": f"{body.params[0] / 2:.6g}", "pos": fmt(pos), "mass": mass}
    if body.shape == "capsule":
        half = _z_up(np.array([0.0, body.params[1] / 2, 0.0]))  # the capsule's axis is its Y
        return {"type": "capsule", "fromto": fmt(np.concatenate([pos - half, pos + half])),
                "size": f"{body.params[0] / 2:.6g}", "mass": mass}
    size = np.abs(_z_up(body.params)) / 2
    return {"type": "box", "size": fmt(size), "pos": fmt(pos), "mass": mass}


def _limit(joint) -> tuple[float, float] | None:
    lo, hi = joint.lim_low, joint.lim_high
    if joint.type == "revolute":
        return None if lo[0] > hi[0] else (math.degrees(lo[0]), math.degrees(hi[0]))
    valid = lo <= hi
    if not valid.any():
        return None
    cone = float(np.max(np.maximum(np.abs(lo), np.abs(hi))[valid]))
    return None if cone >= math.pi * 0.95 else (0.0, math.degrees(cone))


def build_deepmimic(
    character: DeepMimicCharacter, skeleton: Skeleton, gains: GainConfig | None = None
) -> Character:
    """The humanoid as a :class:`Character`; ``skeleton`` is the Z-up skeleton of the clips."""
    joints = character.joints
    kept = [j for j, jt in enumerate(joints) if jt.type != "fixed"]
    index = {j: b for b, j in enumerate(kept)}
    bodies: list[BodySpec] = []
    for j in kept:
        jt = joints[j]
        parent = -1 if jt.parent < 0 else index[jt.parent]
        pos = skeleton.offsets[j].numpy() if jt.parent >= 0 else np.array([0.0, 0.0, 1.0])
        dof = {"none": "free", "spherical": "ball", "revolute": "hinge"}[jt.type]
        bodies.append(BodySpec(
            name=jt.name, parent=parent, skeleton_joint=j, pos=pos, dof=dof,
            axis=skeleton.hinge_axes[j].numpy(), range_deg=None if dof == "free" else _limit(jt),
            geoms=[_geom(character.bodies[j], np.zeros(3))],
        ))
    for j, jt in enumerate(joints):
        if jt.type == "fixed":  # e.g. a wrist: its hand goes onto the forearm
            bodies[index[jt.parent]].geoms.append(_geom(character.bodies[j], skeleton.offsets[j].numpy()))
    total = float(sum(b.mass for b in character.bodies))
    return assemble("deepmimic_humanoid", bodies, head=index[joints_named(character, HEAD_JOINT)],
                    total_mass=total, gains=gains)


def joints_named(character: DeepMimicCharacter, name: str) -> int:
    names = [j.name for j in character.joints]
    if name not in names:
        raise ValueError(f"unknown joint {name!r}; known: {names}")
    return names.index(name)
