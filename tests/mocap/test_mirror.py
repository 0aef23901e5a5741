"""Tests of mirrored clips (``#mirror``): the left/right swap, the reflection, and what FK makes of them."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch
from conftest import SHARED_DATA, synthetic_clip, synthetic_skeleton, write_synthetic_deepmimic

from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_from_euler, quat_rotate, quat_to_matrix
from supertrack.mocap.database import load_database
from supertrack.mocap.mirror import WORLD_AXIS, mirror_clip, mirror_map, mirror_pairs, reflect_quat
from supertrack.mocap.skeleton import Skeleton, forward_kinematics
from supertrack.mocap.spec import SpecOptions, split_spec

LAFAN_WALK = SHARED_DATA / "lafan1" / "walk4_subject1.bvh"
CMU_131 = SHARED_DATA / "cmu" / "131_01.bvh"


def quiet(_: str) -> None:
    pass


def _flip(axis: int) -> torch.Tensor:
    m = torch.eye(3, dtype=torch.float64)
    m[axis, axis] = -1.0
    return m


def _skeleton(names: list[str], parents: list[int], offsets: list[tuple]) -> Skeleton:
    n = len(names)
    return Skeleton(names, parents, torch.tensor(offsets, dtype=torch.float64), ["free"] + ["ball"] * (n - 1),
                    torch.tensor([[1.0, 0.0, 0.0]] * n, dtype=torch.float64))


def _random_motion(clip, seed: int = 0):
    """``clip`` with every joint turned by a random rotation of up to ~1 rad on each frame, and a wandering root."""
    g = torch.Generator().manual_seed(seed)
    f, j = clip.num_frames, clip.skeleton.num_joints
    euler = (torch.rand(f, j, 3, generator=g, dtype=torch.float64) - 0.5) * 2.0
    root = clip.root_pos + torch.randn(f, 3, generator=g, dtype=torch.float64) * 0.3
    return dataclasses.replace(clip, rot_l=quat_from_euler(euler, "xyz"), root_pos=root)


def test_reflect_quat_worked_case():
    """A quarter turn about z seen in the mirror y -> -y is a quarter turn the other way: it takes x to -y,
    where the mirror puts the +y that the turn takes x to. Turns about the flipped axis stay as they are."""
    h = math.sqrt(0.5)
    qz = torch.tensor([h, 0.0, 0.0, h], dtype=torch.float64)
    got = reflect_quat(qz, axis=1)
    assert torch.allclose(got, torch.tensor([h, 0.0, 0.0, -h], dtype=torch.float64))
    x = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose(quat_rotate(got, x), torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64), atol=1e-12)
    qy = torch.tensor([h, 0.0, h, 0.0], dtype=torch.float64)
    assert torch.equal(reflect_quat(qy, axis=1), qy)
    # As matrices: M R M for every axis, on random rotations.
    q = quat_from_euler(torch.rand(16, 3, dtype=torch.float64) * 3.0, "xyz")
    for axis in range(3):
        m = _flip(axis)
        assert torch.allclose(quat_to_matrix(reflect_quat(q, axis)), m @ quat_to_matrix(q) @ m, atol=1e-12)


@pytest.mark.parametrize(("names", "pairs"), [
    (["Hips", "LeftUpLeg", "RightUpLeg", "Spine"], {1: 2}),  # LaFAN1
    (["root", "chest", "right_hip", "left_hip"], {2: 3}),  # DeepMimic
    (["root", "lhipjoint", "rhipjoint", "lowerback"], {1: 2}),  # CMU: the l/r prefix, and 'lowerback' alone
    (["Hips", "LHipJoint", "RHipJoint", "LowerBack"], {1: 2}),  # CMU as converted to BVH (../shared/data/cmu)
    (["hip", "lThigh", "rThigh", "abdomen"], {1: 2}),  # DAZ / Poser
    (["pelvis", "L_Hip", "R_Hip", "spine"], {1: 2}),
    (["pelvis", "hip.l", "hip.r", "spine"], {1: 2}),
    (["Bip01", "Bip01 L Thigh", "Bip01 R Thigh", "Bip01 Spine"], {1: 2}),
])
def test_pairs_come_from_the_names(names: list[str], pairs: dict[int, int]):
    skel = _skeleton(names, [-1, 0, 0, 0], [(0, 0, 0)] * 4)
    want = list(range(4))
    for a, b in pairs.items():
        want[a], want[b] = b, a
    assert mirror_pairs(skel) == want


def test_bad_skeletons_are_refused_by_name():
    with pytest.raises(SupertrackError, match="no left/right joint pairs.*Hips, Spine"):
        mirror_pairs(_skeleton(["Hips", "Spine"], [-1, 0], [(0, 0, 0)] * 2))
    with pytest.raises(SupertrackError, match="parents"):  # a pair whose parents are not a pair
        mirror_pairs(_skeleton(["Hips", "Spine", "LeftArm", "RightArm"], [-1, 0, 0, 1], [(0, 0, 0)] * 4))
    lopsided = _skeleton(["Hips", "LeftUpLeg", "RightUpLeg"], [-1, 0, 0], [(0, 0, 0), (0.1, 0, -0.1), (-0.3, 0, -0.1)])
    with pytest.raises(SupertrackError, match="not left/right symmetric.*'LeftUpLeg' and 'RightUpLeg'.*0.200 m apart"):
        mirror_map(lopsided)
    legs = _skeleton(["Hips", "LeftUpLeg", "RightUpLeg"], [-1, 0, 0], [(0, 0, 0), (0, 0.1, -0.4), (0, -0.1, -0.4)])
    legs.dofs[1] = legs.dofs[2] = "hinge"
    legs.hinge_axes[1] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    legs.hinge_axes[2] = torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64)  # x mirrored in y is x: either sign
    assert mirror_map(legs) == ([0, 2, 1], 1)
    legs.hinge_axes[2] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    with pytest.raises(SupertrackError, match="hinge 'LeftUpLeg' turns about"):
        mirror_map(legs)
    legs.dofs[2] = "ball"
    with pytest.raises(SupertrackError, match="'LeftUpLeg' is a hinge joint and its pair 'RightUpLeg' a ball joint"):
        mirror_map(legs)
    # Bones 1 cm apart in length (as a real subject's are) still mirror.
    assert mirror_map(_skeleton(["Hips", "LeftUpLeg", "RightUpLeg"], [-1, 0, 0],
                                [(0, 0, 0), (0.1, 0, -0.42), (-0.1, 0, -0.43)])) == ([0, 2, 1], 0)


def _check_mirrored_fk(clip, mirrored, rest_axis: int, atol: float = 1e-9) -> None:
    """pos'_j = M_w pos_σ(j) and R'_j = M_w R_σ(j) M_r on every frame (to ``atol``: a real skeleton is symmetric
    only to its file's digits)."""
    sigma, axis = mirror_map(clip.skeleton)
    assert axis == rest_axis
    pos, rot = forward_kinematics(clip.skeleton, clip.root_pos, clip.rot_l)  # [F, J, 3], [F, J, 4]
    pos_m, rot_m = forward_kinematics(mirrored.skeleton, mirrored.root_pos, mirrored.rot_l)
    m_w, m_r = _flip(WORLD_AXIS), _flip(rest_axis)
    assert torch.allclose(pos_m, pos[:, sigma] @ m_w.T, atol=atol)
    assert torch.allclose(quat_to_matrix(rot_m), m_w @ quat_to_matrix(rot[:, sigma]) @ m_r, atol=1e-9)


def test_fk_of_the_mirrored_clip_is_the_reflection_with_sides_swapped():
    """On the synthetic skeleton (symmetric about x at rest, so the root also takes a half turn) with random
    rotations on every joint, and on a skeleton symmetric about y at rest (LaFAN1's case: no half turn)."""
    clip = _random_motion(synthetic_clip(30))
    mirrored = mirror_clip(clip)
    assert mirrored.name == "synthetic[mirror]" and mirrored.rot_l.shape == clip.rot_l.shape
    _check_mirrored_fk(clip, mirrored, rest_axis=0)
    turn = torch.tensor([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], dtype=torch.float64)  # rest x -> y
    skel = synthetic_skeleton()
    skel_y = dataclasses.replace(skel, offsets=quat_rotate(turn.expand(skel.num_joints, 4), skel.offsets))
    clip_y = dataclasses.replace(clip, skeleton=skel_y)
    _check_mirrored_fk(clip_y, mirror_clip(clip_y), rest_axis=1)


def test_mirroring_twice_gives_the_clip_back():
    clip = _random_motion(synthetic_clip(20), seed=3)
    twice = mirror_clip(mirror_clip(clip))
    assert torch.equal(twice.root_pos, clip.root_pos)
    same_turn = (twice.rot_l * clip.rot_l).sum(-1).abs()  # |<q, q'>| = 1: the same rotation, either sign
    assert torch.allclose(same_turn, torch.ones_like(same_turn), atol=1e-12)


def test_mirror_in_a_data_spec(tmp_path: Path):
    """``#mirror`` is a flag (a value is refused); the loaded clips are named ``[mirror]``, tagged ``mirrored``, and
    beside the plain spec make a database of both sides. The DeepMimic humanoid's hinge knees and elbows mirror."""
    assert split_spec("lafan1#mirror#exclude=ground") == ("lafan1", SpecOptions(frozenset({"ground"}), mirror=True))
    with pytest.raises(SupertrackError, match="#mirror takes no value"):
        split_spec("lafan1#mirror=yes")
    known = "known: .*#tag=..., #mirror, #root-above=...$"
    with pytest.raises(SupertrackError, match=f"'#mirrored' is not an option; {known}"):
        split_spec("lafan1#mirrored")
    motion = write_synthetic_deepmimic(tmp_path / "dm")
    db = load_database([str(motion), f"{motion}#mirror"], progress=quiet)
    plain, mirrored = db.clips
    assert mirrored.name == "synthetic[mirror]" and "mirrored" in db.tags[1] and "mirrored" not in db.tags[0]
    assert db.weights[0] == pytest.approx(db.weights[1])
    _check_mirrored_fk(plain, mirrored, rest_axis=1)
    skel = plain.skeleton
    knee, other = skel.index("right_knee"), skel.index("left_knee")
    assert skel.dofs[knee] == "hinge" and mirror_pairs(skel)[knee] == other


@pytest.mark.skipif(not LAFAN_WALK.exists(), reason="needs the shared motion data")
def test_a_lafan1_take_mirrors():
    """LaFAN1's skeleton is symmetric about its rest frame's y (the file's z) to a tenth of a millimetre, and
    its mirrored take keeps each foot's height (the mirror plane holds the up axis) on the other foot."""
    clip = load_database(str(LAFAN_WALK), progress=quiet).clips[0]
    mirrored = load_database(f"{LAFAN_WALK}#mirror", progress=quiet).clips[0]
    _check_mirrored_fk(clip, mirrored, rest_axis=1, atol=1e-4)
    skel = clip.skeleton
    pos, _ = forward_kinematics(skel, clip.root_pos, clip.rot_l)
    pos_m, _ = forward_kinematics(skel, mirrored.root_pos, mirrored.rot_l)
    left, right = skel.index("LeftFoot"), skel.index("RightFoot")
    assert torch.allclose(pos_m[:, left, 2], pos[:, right, 2], atol=1e-4)


@pytest.mark.skipif(not CMU_131.exists(), reason="needs the shared motion data")
def test_a_cmu_take_mirrors():
    """The CMU skeleton (LHipJoint / RHipJoint, LThumb / RThumb) pairs every side joint, is symmetric at rest to
    within its bones' allowance, and a cut and mirrored take is named for both."""
    clip = load_database(f"{CMU_131}#seconds=0-2", progress=quiet).clips[0]
    mirrored = load_database(f"{CMU_131}#seconds=0-2#mirror", progress=quiet).clips[0]
    assert mirrored.name == "131_01[0-2s][mirror]"
    skel = clip.skeleton
    sigma = mirror_pairs(skel)
    unpaired = [n for j, n in enumerate(skel.names) if sigma[j] == j]
    assert all("Left" not in n and "Right" not in n and not n.startswith(("L", "R")) for n in unpaired), unpaired
    pos, _ = forward_kinematics(skel, clip.root_pos, clip.rot_l)
    pos_m, _ = forward_kinematics(skel, mirrored.root_pos, mirrored.rot_l)
    # A real subject's bones differ side to side by up to a couple of centimetres: the mirrored joints land
    # within that of the reflected ones.
    assert float((pos_m - pos[:, sigma] @ _flip(WORLD_AXIS).T).norm(dim=-1).max()) < 0.1


DM_LONG = SHARED_DATA / "deepmimic" / "long"


@pytest.mark.skipif(not DM_LONG.exists(), reason="needs the shared motion data")
def test_deepmimic_long_walk_mirrors_onto_deepmimics_own_mirror():
    """DeepMimic ships long_walk1 and its own long_walk1_mirror: ``#mirror`` of the first is the second, every
    joint's rotation (the root's too) and the root's path, to float rounding. An independent check of the swap, the
    reflection and the plane."""
    mine = load_database(f"{DM_LONG / 'humanoid3d_long_walk1.txt'}#mirror", progress=quiet).clips[0]
    theirs = load_database(str(DM_LONG / "humanoid3d_long_walk1_mirror.txt"), progress=quiet).clips[0]
    assert mine.num_frames == theirs.num_frames
    same_turn = (mine.rot_l * theirs.rot_l).sum(-1).abs()  # [F, J]: 1 where the rotations are equal
    assert float((1.0 - same_turn).abs().max()) < 1e-9
    assert torch.allclose(mine.root_pos, theirs.root_pos, atol=1e-9)
