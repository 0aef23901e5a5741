"""Tests of skeletons and clips: forward kinematics, Y-up to Z-up, resampling, seamless loops."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import synthetic_clip, synthetic_skeleton

from supertrack.math.quat import (
    quat_angle,
    quat_conj,
    quat_from_axis_angle,
    quat_from_euler,
    quat_identity,
    quat_mul,
    quat_rotate,
    quat_slerp,
)
from supertrack.mocap.skeleton import (
    Clip,
    Skeleton,
    forward_kinematics,
    make_seamless,
    reorder_joints,
    resample,
    y_up_to_z_up,
)

D = torch.float64
H = math.sqrt(0.5)
QX90 = torch.tensor([H, H, 0.0, 0.0], dtype=D)
QY90 = torch.tensor([H, 0.0, H, 0.0], dtype=D)
QZ90 = torch.tensor([H, 0.0, 0.0, H], dtype=D)
EZ = torch.tensor([0.0, 0.0, 1.0], dtype=D)


def chain(offsets: list[tuple[float, float, float]]) -> Skeleton:
    """A chain root -> j1 -> j2 ... with the given offsets (the root's first)."""
    n = len(offsets)
    return Skeleton(
        names=[f"j{i}" for i in range(n)], parents=list(range(-1, n - 1)),
        offsets=torch.tensor(offsets, dtype=D), dofs=["free"] + ["ball"] * (n - 1),
        hinge_axes=torch.tensor([[1.0, 0.0, 0.0]] * n, dtype=D),
    )


def z_turn_clip(angles: list[float], fps: float, cyclic: bool = False) -> Clip:
    """A 2-joint clip whose child turns about z by ``angles`` (one per frame); root moves along x."""
    skel = chain([(0, 0, 0), (1, 0, 0)])
    f = len(angles)
    rot = quat_identity((f, 2), dtype=D)
    rot[:, 1] = quat_from_axis_angle(EZ.expand(f, 3), torch.tensor(angles, dtype=D))
    root = torch.stack((torch.arange(f, dtype=D), torch.zeros(f, dtype=D), torch.ones(f, dtype=D)), -1)
    return Clip("turn", skel, root, rot, fps, cyclic=cyclic)


def same_rotation(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-9) -> bool:
    """Whether ``a`` and ``b`` are the same rotations up to sign."""
    return bool(quat_angle(a, b).max() < atol)


def test_skeleton_checks_its_fields():
    """Skeleton rejects parents out of topological order, unknown dof types and mismatched sizes."""
    with pytest.raises(ValueError, match="topologically"):
        Skeleton(["a", "b"], [-1, 1], torch.zeros(2, 3), ["free", "ball"], torch.zeros(2, 3))
    with pytest.raises(ValueError, match="unknown dof"):
        Skeleton(["a", "b"], [-1, 0], torch.zeros(2, 3), ["free", "slider"], torch.zeros(2, 3))
    with pytest.raises(ValueError, match="disagree"):
        Skeleton(["a", "b"], [-1, 0], torch.zeros(3, 3), ["free", "ball"], torch.zeros(2, 3))


def test_index_children_and_rest_positions():
    """index names a joint (ValueError lists the known ones), children lists kids, rest sums offsets."""
    skel = synthetic_skeleton()
    assert skel.index("l_knee") == 6
    with pytest.raises(ValueError, match="known"):
        skel.index("tail")
    assert skel.children(0) == [1, 5, 9]
    rest = skel.rest_positions()
    assert torch.allclose(rest[skel.index("l_ankle")], torch.tensor([0.1, 0.0, -0.89], dtype=D))
    assert torch.allclose(rest[skel.index("head")], torch.tensor([0.0, 0.0, 0.65], dtype=D))


def test_forward_kinematics_three_joint_chain_by_hand():
    """Root at (1, 2, 3) turned z90, child at offset (1, 0, 0) turned x90, grandchild at (0, 1, 0).

    By hand: child at (1, 2, 3) + Rz90 (1, 0, 0) = (1, 3, 3) with world rotation z90 (x) x90 =
    (1/2)(1, 1, 1, 1) (120 degrees about (1, 1, 1), taking y to z), grandchild at (1, 3, 3) + z = (1, 3, 4).
    """
    skel = chain([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    root = torch.tensor([1.0, 2.0, 3.0], dtype=D)
    rot_l = torch.stack((QZ90, QX90, quat_identity(dtype=D)))
    pos, rot = forward_kinematics(skel, root, rot_l)
    assert torch.allclose(pos, torch.tensor([[1.0, 2.0, 3.0], [1.0, 3.0, 3.0], [1.0, 3.0, 4.0]], dtype=D))
    half = torch.tensor([0.5, 0.5, 0.5, 0.5], dtype=D)
    assert torch.allclose(rot, torch.stack((QZ90, half, half)))


def test_forward_kinematics_batches_over_frames():
    """FK of a batch of frames equals FK of each frame alone."""
    clip = synthetic_clip(frames=10)
    pos, rot = forward_kinematics(clip.skeleton, clip.root_pos, clip.rot_l)
    assert pos.shape == (10, 19, 3) and rot.shape == (10, 19, 4)
    p3, r3 = forward_kinematics(clip.skeleton, clip.root_pos[3], clip.rot_l[3])
    assert torch.allclose(pos[3], p3) and torch.allclose(rot[3], r3)


def test_y_up_to_z_up_maps_axes_by_hand():
    """Offset (0, 1, 0) becomes (0, 0, 1), root (1, 2, 3) becomes (1, -3, 2), a turn about y one about z."""
    skel = chain([(0, 0, 0), (0, 1, 0)])
    skel.end_sites[1] = torch.tensor([0.0, 0.5, 0.0], dtype=D)
    root = torch.tensor([[1.0, 2.0, 3.0]], dtype=D)
    rot = torch.stack((QY90, quat_identity(dtype=D)))[None]  # [1, 2, 4]
    skel_z, root_z, rot_z = y_up_to_z_up(skel, root, rot)
    assert torch.allclose(skel_z.offsets[1], torch.tensor([0.0, 0.0, 1.0], dtype=D))
    assert torch.allclose(skel_z.end_sites[1], torch.tensor([0.0, 0.0, 0.5], dtype=D))
    assert torch.allclose(skel_z.hinge_axes[1], torch.tensor([1.0, 0.0, 0.0], dtype=D))  # x stays x
    assert torch.allclose(root_z, torch.tensor([[1.0, -3.0, 2.0]], dtype=D))
    assert torch.allclose(rot_z[0, 0], QZ90)  # heading about Y-up's up is heading about Z
    assert torch.equal(skel.offsets[1], torch.tensor([0.0, 1.0, 0.0], dtype=D))  # input untouched


def test_y_up_to_z_up_commutes_with_forward_kinematics():
    """FK of the converted motion is the converted FK: positions rotated by x90, rotations conjugated."""
    clip = synthetic_clip(frames=12)
    pos, rot = forward_kinematics(clip.skeleton, clip.root_pos, clip.rot_l)
    skel_z, root_z, rot_lz = y_up_to_z_up(clip.skeleton, clip.root_pos, clip.rot_l)
    pos_z, rot_z = forward_kinematics(skel_z, root_z, rot_lz)
    r = QX90.expand_as(rot)
    assert torch.allclose(pos_z, quat_rotate(r, pos), atol=1e-12)
    assert torch.allclose(rot_z, quat_mul(quat_mul(r, rot), quat_conj(r)), atol=1e-12)


def test_resample_30_to_60_doubles_frames_and_slerps_midpoints():
    """Five frames at 30 Hz become nine at 60 Hz: even frames are the old ones, odd ones midpoints."""
    angles = [0.0, 0.4, 0.8, 1.2, 1.6]
    clip = z_turn_clip(angles, fps=30.0)
    out = resample(clip, 60.0)
    assert out.fps == 60.0 and out.num_frames == 2 * len(angles) - 1
    assert math.isclose(out.duration, clip.duration)
    assert torch.allclose(out.root_pos[:, 0], torch.arange(9, dtype=D) / 2)  # linear root
    # By hand: the child turns 0.2 rad per 60 Hz frame.
    expected = quat_from_axis_angle(EZ.expand(9, 3), 0.2 * torch.arange(9, dtype=D))
    assert same_rotation(out.rot_l[:, 1], expected)
    mid = quat_slerp(clip.rot_l[:-1], clip.rot_l[1:], torch.full((4, 2), 0.5, dtype=D))
    assert same_rotation(out.rot_l[1::2], mid)
    assert same_rotation(out.rot_l[0::2], clip.rot_l)


def test_resample_keeps_neighbouring_quaternions_on_one_side():
    """Resampled rotations are unrolled: neighbouring quaternions have positive dot products."""
    clip = z_turn_clip([0.0, 1.5, 3.0, 4.5, 6.0], fps=30.0)  # passes w = 0
    out = resample(clip, 60.0)
    assert bool(((out.rot_l[1:] * out.rot_l[:-1]).sum(-1) > 0).all())


def test_resample_at_same_rate_is_identity():
    """Resampling a 60 Hz clip to 60 Hz keeps every frame."""
    clip = synthetic_clip(frames=7)
    out = resample(clip, 60.0)
    assert out.num_frames == 7 and torch.equal(out.rot_l, clip.rot_l)


def test_make_seamless_closes_the_loop_and_keeps_travel():
    """After make_seamless a cyclic clip's last rotations and root height equal the first; xy travel stays.

    By hand: a joint turning linearly 0 -> 0.3 rad about z over the cycle has the error rotz(-0.3)
    spread linearly, so it becomes the identity at every frame.
    """
    f = 11
    clip = z_turn_clip([0.3 * i / (f - 1) for i in range(f)], fps=60.0, cyclic=True)
    clip.root_pos[:, 2] = 1.0 + 0.05 * torch.linspace(0, 1, f, dtype=D)  # height drifts 5 cm
    clip.rot_l[:, 0] = quat_from_euler(torch.tensor([0.1, 0.2, 0.3], dtype=D), "xyz")
    clip.rot_l[-1, 0] = quat_from_euler(torch.tensor([0.1, 0.2, 0.45], dtype=D), "xyz")
    out = make_seamless(clip)
    assert same_rotation(out.rot_l[-1], out.rot_l[0])
    assert same_rotation(out.rot_l[0], clip.rot_l[0])  # the first frame does not move
    assert same_rotation(out.rot_l[:, 1], quat_identity((f,), dtype=D))
    assert math.isclose(float(out.root_pos[-1, 2]), float(out.root_pos[0, 2]), abs_tol=1e-12)
    assert torch.equal(out.root_pos[:, :2], clip.root_pos[:, :2])  # horizontal travel kept
    assert float(out.root_pos[-1, 0] - out.root_pos[0, 0]) == f - 1


def test_make_seamless_on_real_synthetic_cycle():
    """The synthetic walk (one cycle a second) over 61 frames is already closed; make_seamless keeps it."""
    clip = synthetic_clip(frames=61, cyclic=True)
    out = make_seamless(clip)
    assert same_rotation(out.rot_l, clip.rot_l, atol=1e-6)


def test_make_seamless_leaves_non_cyclic_clips():
    """A clip not marked cyclic comes back unchanged."""
    clip = z_turn_clip([0.0, 0.1, 0.5], fps=60.0, cyclic=False)
    assert make_seamless(clip) is clip


def test_clip_frames_and_duration():
    """num_frames counts frames and duration is (frames - 1) / fps."""
    clip = synthetic_clip(frames=121, fps=60.0)
    assert clip.num_frames == 121 and math.isclose(clip.duration, 2.0)


def test_reordered_joints_are_the_same_motion():
    """The synthetic clip with its legs listed after its arms: each joint's name, parent (by name), offset,
    kind, end site and rotations move with it, so forward kinematics gives every joint where it was; an
    order with a child before its parent, or other joints, is refused."""
    clip = synthetic_clip(30)
    sk = clip.skeleton
    arms = [n for n in sk.names if n.startswith(("l_s", "l_e", "l_w", "r_s", "r_e", "r_w"))]
    order = [n for n in sk.names if n not in arms][:5] + arms + [n for n in sk.names if n not in arms][5:]
    got = reorder_joints(clip, order)
    assert got.skeleton.names == order
    for j, name in enumerate(order):
        o = sk.index(name)
        parent = got.skeleton.parents[j]
        assert (parent < 0 and sk.parents[o] < 0) or got.skeleton.names[parent] == sk.names[sk.parents[o]]
        assert torch.equal(got.skeleton.offsets[j], sk.offsets[o]) and got.skeleton.dofs[j] == sk.dofs[o]
        assert torch.equal(got.rot_l[:, j], clip.rot_l[:, o])
    assert {got.skeleton.names[j] for j in got.skeleton.end_sites} == {sk.names[j] for j in sk.end_sites}
    a, _ = forward_kinematics(sk, clip.root_pos, clip.rot_l)
    b, _ = forward_kinematics(got.skeleton, got.root_pos, got.rot_l)
    assert torch.equal(b, a[:, [sk.index(n) for n in order]])
    with pytest.raises(ValueError, match="topologically"):
        reorder_joints(clip, [sk.names[0], "l_knee", *[n for n in sk.names[1:] if n != "l_knee"]])
    with pytest.raises(ValueError, match="'tail'"):
        reorder_joints(clip, [*sk.names[:-1], "tail"])
