"""Tests of building a MuJoCo character from a mocap skeleton: joint selection, shapes, masses, gains."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from conftest import SHARED_DATA, synthetic_clip, synthetic_skeleton

from supertrack.character.from_skeleton import build_from_skeleton, select_joints
from supertrack.character.mjcf import GainConfig
from supertrack.mocap.database import load_database
from supertrack.mocap.skeleton import Skeleton

D = torch.float64
needs_data = pytest.mark.skipif(not SHARED_DATA.exists(), reason="needs the shared motion data")


def skeleton_of(joints: list[tuple[str, int, tuple[float, float, float]]], ends=None, dofs=None) -> Skeleton:
    """A skeleton from ``(name, parent, offset)`` rows, all ball joints but the root."""
    n = len(joints)
    names = [j[0] for j in joints]
    return Skeleton(
        names=names, parents=[j[1] for j in joints], offsets=torch.tensor([j[2] for j in joints], dtype=D),
        dofs=dofs or ["free"] + ["ball"] * (n - 1), hinge_axes=torch.tensor([[1.0, 0.0, 0.0]] * n, dtype=D),
        end_sites={names.index(k): torch.tensor(v, dtype=D) for k, v in (ends or {}).items()},
    )


def with_hip_joints() -> Skeleton:
    """The synthetic skeleton with CMU-style zero-offset joints between the pelvis and each hip."""
    s = synthetic_skeleton()
    rows = []
    for j, name in enumerate(s.names):
        rows.append((name, s.parents[j], tuple(s.offsets[j].tolist())))
    out: list[tuple[str, str | None, tuple]] = []
    for name, p, off in rows:
        parent = None if p < 0 else s.names[p]
        if name in ("l_hip", "r_hip"):
            out.append((f"{name}joint", "pelvis", (0.0, 0.0, 0.0)))
            parent = f"{name}joint"
        out.append((name, parent, off))
    names = [r[0] for r in out]
    ends = {s.names[j]: tuple(v.tolist()) for j, v in s.end_sites.items()}
    return skeleton_of([(n, -1 if p is None else names.index(p), o) for n, p, o in out], ends)


def model_of(character) -> mujoco.MjModel:
    """The compiled MuJoCo model of a character."""
    return mujoco.MjModel.from_xml_string(character.mjcf)


def test_select_drops_zero_offset_joints():
    """A joint sitting on its parent (offset 0, like CMU's LHipJoint) is dropped; its child is kept."""
    skel = skeleton_of([("root", -1, (0, 0, 0)), ("hipjoint", 0, (0, 0, 0)), ("hip", 1, (0.1, 0, -0.05)),
                        ("knee", 2, (0, 0, -0.4))], ends={"knee": (0, 0, -0.4)})
    assert select_joints(skel) == [0, 2, 3]
    # 5 mm is below the 1 cm default, 2 cm is not.
    skel.offsets[1] = torch.tensor([0.005, 0.0, 0.0], dtype=D)
    assert select_joints(skel) == [0, 2, 3]
    skel.offsets[1] = torch.tensor([0.02, 0.0, 0.0], dtype=D)
    assert select_joints(skel) == [0, 1, 2, 3]


def test_select_drops_short_end_chains():
    """A finger chain reaching 2.5 cm (< 5 cm) from its first joint is dropped whole; a 20 cm forearm stays.

    By hand: tip extent = its end site 1 cm; finger extent = 1.5 cm bone + 1 cm = 2.5 cm; forearm
    extent = its own 20 cm end site.
    """
    skel = skeleton_of(
        [("root", -1, (0, 0, 0)), ("arm", 0, (0.3, 0, 0)), ("forearm", 1, (0.25, 0, 0)),
         ("finger", 2, (0.03, 0, 0)), ("tip", 3, (0.015, 0, 0))],
        ends={"forearm": (0.2, 0, 0), "tip": (0.01, 0, 0)},
    )
    assert select_joints(skel) == [0, 1, 2]
    assert select_joints(skel, min_extent=0.02) == [0, 1, 2, 3]  # 2.5 cm passes, the 1 cm tip does not


def test_select_keeps_leaves_without_geometry_and_drops_fixed():
    """A leaf with no end site (extent unknown) is kept; a 'fixed' joint is dropped."""
    skel = skeleton_of([("root", -1, (0, 0, 0)), ("a", 0, (0, 0, 0.3)), ("b", 0, (0, 0.2, 0))],
                       dofs=["free", "ball", "fixed"])
    assert select_joints(skel) == [0, 1]


def test_synthetic_character_builds_with_requested_mass():
    """The synthetic skeleton keeps all 19 joints, and MuJoCo's total mass is the requested 55 kg."""
    clip = synthetic_clip()
    ch = build_from_skeleton(clip.skeleton, "syn", [clip], total_mass=55.0)
    assert ch.num_bodies == 19 and ch.num_joints == 18 and ch.mass == 55.0
    assert sorted(ch.body_names) == sorted(clip.skeleton.names)
    m = model_of(ch)
    assert m.nbody - 1 == ch.num_bodies
    assert math.isclose(float(m.body_subtreemass[1]), 55.0, rel_tol=1e-5)
    assert ch.joint_dofs == ["free"] + ["ball"] * 18
    # Depth-first order: parents come first and agree with MuJoCo's tree.
    assert all(p < b for b, p in enumerate(ch.body_parents) if b > 0)
    assert [int(m.body_parentid[b + 1]) - 1 for b in range(ch.num_bodies)] == ch.body_parents
    assert [ch.skeleton_joints[b] for b in range(ch.num_bodies)] == [clip.skeleton.index(n) for n in ch.body_names]


def test_head_is_highest_leaf_and_feet_lowest():
    """The head body is the highest leaf; the foot boxes (ankles, toes) are the lowest geoms, level."""
    ch = build_from_skeleton(synthetic_skeleton(), "syn")
    assert ch.body_names[ch.head] == "head"
    m = model_of(ch)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # qpos0: the rest pose, root 1 m up
    body = [m.body(int(m.geom_bodyid[g])).name for g in range(m.ngeom)]
    boxes = {body[g] for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX}
    assert boxes == {"l_ankle", "l_toe", "r_ankle", "r_toe"}
    char_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] > 0]
    top = {g: _geom_top(m, d, g) for g in char_geoms}
    low = {g: _geom_bottom(m, d, g) for g in char_geoms}
    assert body[max(top, key=top.get)] == "head"
    assert body[min(low, key=low.get)] in boxes
    for g in char_geoms:
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            assert np.allclose(d.geom_xmat[g].reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-6)  # level
    soles = sorted(low[g] for g in char_geoms if body[g] in ("l_toe", "r_toe"))
    assert math.isclose(soles[0], soles[1], abs_tol=1e-9)


def _corners(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
    """Extreme points along world z of geom ``g`` (corners of boxes, axis ends of capsules)."""
    mat = d.geom_xmat[g].reshape(3, 3)
    size = m.geom_size[g]
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        return d.geom_xpos[g] + (signs * size) @ mat.T
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return d.geom_xpos[g] + np.array([[0, 0, -size[1]], [0, 0, size[1]]]) @ mat.T
    return d.geom_xpos[g][None]


def _geom_top(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> float:
    """Highest z of geom ``g``."""
    r = 0.0 if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX else m.geom_size[g][0]
    return float(_corners(m, d, g)[:, 2].max() + r)


def _geom_bottom(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> float:
    """Lowest z of geom ``g``."""
    r = 0.0 if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX else m.geom_size[g][0]
    return float(_corners(m, d, g)[:, 2].min() - r)


def test_zero_offset_joint_is_skipped_in_the_tree():
    """With CMU-style zero-offset hip joints the character still has 19 bodies and the hips hang from the pelvis."""
    skel = with_hip_joints()
    assert skel.num_joints == 21
    ch = build_from_skeleton(skel, "hips")
    assert ch.num_bodies == 19 and "l_hipjoint" not in ch.body_names
    pelvis = ch.body_index("pelvis")
    for side in ("l", "r"):
        hip = ch.body_index(f"{side}_hip")
        assert ch.body_parents[hip] == pelvis
        assert ch.skeleton_joints[hip] == skel.index(f"{side}_hip")
        assert torch.allclose(ch.body_pos[hip], torch.tensor([0.1 if side == "l" else -0.1, 0.0, -0.05]))


def test_joint_limits_from_clips_are_largest_rotation_plus_30_degrees():
    """The left hip swings at most 0.4 rad and the shoulder 1.3 rad, so their cones are those plus 30 degrees."""
    clip = synthetic_clip()  # frame 15 (t = 1/4 s) holds both maxima exactly
    ch = build_from_skeleton(clip.skeleton, "syn", [clip])
    m = model_of(ch)
    for name, worst in (("l_hip", 0.4), ("l_shoulder", 1.3), ("spine", 0.0)):
        jnt = m.joint(name)
        assert bool(m.jnt_limited[jnt.id])
        assert np.allclose(m.jnt_range[jnt.id], [0.0, worst + math.radians(30.0)], atol=1e-3)  # MJCF keeps 4 digits


def test_joint_limit_dropped_past_170_degrees():
    """A joint that the clip turns by 150 degrees (150 + 30 >= 170) gets no limit."""
    clip = synthetic_clip(frames=30)
    elbow = clip.skeleton.index("l_elbow")
    clip.rot_l[10, elbow] = torch.tensor([math.cos(math.radians(75)), 0.0, 0.0, math.sin(math.radians(75))], dtype=D)
    m = model_of(build_from_skeleton(clip.skeleton, "syn", [clip]))
    assert not bool(m.jnt_limited[m.joint("l_elbow").id])
    assert bool(m.jnt_limited[m.joint("r_elbow").id])


def test_joint_limits_by_role_without_clips():
    """Without clips the thigh cone is 120 degrees and the head's 60 degrees."""
    m = model_of(build_from_skeleton(synthetic_skeleton(), "syn"))
    assert np.allclose(m.jnt_range[m.joint("l_hip").id], [0.0, math.radians(120.0)])
    assert np.allclose(m.jnt_range[m.joint("head").id], [0.0, math.radians(60.0)])


def test_gains_follow_carried_mass():
    """With kp = 10 N m/rad per carried kg (no total-mass term, no cap), kp is 10 x MuJoCo's subtree mass."""
    gains = GainConfig(per_total_kg=0.0, per_carried_kg=10.0, kd_ratio=0.2, stability=1e9)
    ch = build_from_skeleton(synthetic_skeleton(), "syn", gains=gains)
    m = model_of(ch)
    expected = 10.0 * m.body_subtreemass[2:]
    assert float(ch.kp[0]) == 0.0
    assert np.allclose(ch.kp[1:].numpy(), expected, rtol=1e-5)
    assert torch.allclose(ch.kd, 0.2 * ch.kp)
    assert np.allclose(m.jnt_stiffness[1:], expected, rtol=1e-3)  # written into the MJCF
    hip, knee = ch.body_index("l_hip"), ch.body_index("l_knee")
    assert ch.kp[hip] > ch.kp[knee]


def test_default_gains_are_capped_for_light_bodies():
    """Default gains never exceed 0.3 * I / dt^2 for the joint's own rest inertia (stable at 240 Hz)."""
    ch = build_from_skeleton(synthetic_skeleton(), "syn")
    m = model_of(ch)
    for b in range(1, ch.num_bodies):
        dof = m.jnt_dofadr[m.body_jntadr[b + 1]]
        inertia = float(np.min(m.dof_M0[dof : dof + 3]))
        assert float(ch.kp[b]) <= 0.3 * inertia * 240.0**2 * (1 + 1e-5)
        assert float(ch.kp[b]) <= 5.0 * 70.0 + 25.0 * float(m.body_subtreemass[b + 1]) + 1e-3


def test_too_few_leaves_raise():
    """A skeleton with fewer than three leaves (no head and two feet) cannot become a character."""
    skel = skeleton_of([("root", -1, (0, 0, 0)), ("a", 0, (0, 0, 0.3)), ("b", 0, (0, 0, -0.3))])
    with pytest.raises(ValueError, match="head and two feet"):
        build_from_skeleton(skel, "stick")


# CMU 131_01 keeps 19 of its 31 joints: Hips, LeftHip, LeftKnee, LeftAnkle, LeftToe, RightHip, RightKnee,
# RightAnkle, RightToe, Chest, Chest2, Neck, Head, LeftShoulder, LeftElbow, LeftWrist, RightShoulder,
# RightElbow, RightWrist. Dropped: the zero-offset LHipJoint, RHipJoint, lowerback, lowerneck, LeftCollar,
# RightCollar, and the short hand chains lhand, LFingers, LThumb, rhand, RFingers, RThumb.
CMU_BODIES = ["Hips", "LeftHip", "LeftKnee", "LeftAnkle", "LeftToe", "RightHip", "RightKnee", "RightAnkle",
              "RightToe", "Chest", "Chest2", "Neck", "Head", "LeftShoulder", "LeftElbow", "LeftWrist",
              "RightShoulder", "RightElbow", "RightWrist"]
# LaFAN1 walk4 keeps all 22 joints (no zero offsets, no finger chains).
LAFAN_BODIES = ["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe", "RightUpLeg", "RightLeg", "RightFoot",
                "RightToe", "Spine", "Spine1", "Spine2", "Neck", "Head", "LeftShoulder", "LeftArm", "LeftForeArm",
                "LeftHand", "RightShoulder", "RightArm", "RightForeArm", "RightHand"]


@needs_data
@pytest.mark.parametrize("rel, bodies", [("cmu/131_01.bvh", CMU_BODIES), ("lafan1/walk4_subject1.bvh", LAFAN_BODIES)],
                         ids=["cmu", "lafan1"])
def test_real_skeletons_build(rel: str, bodies: list[str]):
    """CMU 131_01 and LaFAN1 walk4 build into characters with the bodies listed above, 70 kg, head 'Head'."""
    db = load_database(str(Path(SHARED_DATA) / rel), progress=lambda _: None)
    ch = build_from_skeleton(db.skeleton, "real", db.clips)
    assert sorted(ch.body_names) == sorted(bodies)
    assert ch.body_names[ch.head] == "Head"
    m = model_of(ch)
    assert m.nbody - 1 == ch.num_bodies
    assert math.isclose(float(m.body_subtreemass[1]), 70.0, rel_tol=1e-5)
    foot_bodies = {m.body(int(m.geom_bodyid[g])).name for g in range(m.ngeom)
                   if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX}
    assert {"LeftToe", "RightToe"} <= foot_bodies
