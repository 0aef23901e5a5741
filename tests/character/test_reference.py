"""Tests of the kinematic reference: finite-difference velocities, joint rotations, cyclic wrap-around."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import deepmimic_walk, synthetic_clip, synthetic_deepmimic, synthetic_skeleton

from supertrack.character.character import Character
from supertrack.character.from_skeleton import build_from_skeleton
from supertrack.character.reference import build_reference, clip_on_character, joint_targets, poses_on_character
from supertrack.math.quat import quat_from_axis_angle, quat_identity, quat_mul
from supertrack.mocap.skeleton import Clip, Skeleton, forward_kinematics

D = torch.float64
FPS = 60.0
EX = torch.tensor([1.0, 0.0, 0.0], dtype=D)
EZ = torch.tensor([0.0, 0.0, 1.0], dtype=D)


@pytest.fixture(scope="module")
def character() -> Character:
    """The synthetic character (built once for the module)."""
    return build_from_skeleton(synthetic_skeleton(), "syn")


def still_clip(frames: int, cyclic: bool = False, skel: Skeleton | None = None) -> Clip:
    """A clip standing still at 0.95 m with every rotation at identity."""
    skel = skel or synthetic_skeleton()
    root = torch.zeros(frames, 3, dtype=D)
    root[:, 2] = 0.95
    return Clip("still", skel, root, quat_identity((frames, skel.num_joints), dtype=D), FPS, cyclic=cyclic)


def turning(rate: float, frames: int, axis: torch.Tensor = EZ) -> torch.Tensor:
    """``[F, 4]`` rotations turning at ``rate`` rad/s about ``axis``, one frame every 1/60 s."""
    t = torch.arange(frames, dtype=D) / FPS
    return quat_from_axis_angle(axis.expand(frames, 3), rate * t)


def test_constant_root_speed_gives_that_speed_everywhere(character: Character):
    """A clip whose root moves at (0.5, -1, 0.2) m/s without turning has that velocity on every body and frame."""
    clip = still_clip(30)
    v = torch.tensor([0.5, -1.0, 0.2], dtype=D)
    clip.root_pos += torch.arange(30, dtype=D)[:, None] / FPS * v
    state, _, joint_vel, carry = clip_on_character(clip, character)
    assert state.pos.shape == (30, 19, 3)
    assert torch.allclose(state.vel, v.float().expand(30, 19, 3), atol=1e-4)  # ends extrapolated too
    assert torch.allclose(state.ang, torch.zeros(30, 19, 3), atol=1e-6)
    assert torch.allclose(joint_vel, torch.zeros_like(joint_vel), atol=1e-6)
    assert torch.equal(carry, torch.zeros(3))


def test_constant_rate_about_z_gives_that_angular_velocity(character: Character):
    """A root turning at 1.5 rad/s about z gives every body angular velocity (0, 0, 1.5), ends included."""
    clip = still_clip(40)
    clip.rot_l[:, 0] = turning(1.5, 40)
    state, joint_rot, joint_vel, _ = clip_on_character(clip, character)
    assert torch.allclose(state.ang, torch.tensor([0.0, 0.0, 1.5]).expand(40, 19, 3), atol=1e-4)
    assert torch.allclose(joint_vel, torch.zeros_like(joint_vel), atol=1e-4)  # no joint moves
    assert torch.allclose(joint_rot, quat_identity((40, 18)), atol=1e-6)
    # A body at horizontal distance r from the root moves at 1.5 r m/s (the shoulder: r = 0.18 m).
    b = character.body_index("l_shoulder")
    speed = state.vel[1:-1, b].norm(dim=-1)
    assert torch.allclose(speed, torch.full_like(speed, 1.5 * 0.18), rtol=1e-3)


def test_joint_turning_at_constant_rate(character: Character):
    """A shoulder turning at 2 rad/s about its own x while the root turns at 1.5 rad/s about z has joint
    velocity (2, 0, 0) in its frame, and world angular velocity 1.5 z + Rz(1.5 t) (2 x) (by hand)."""
    f = 40
    clip = still_clip(f)
    j = clip.skeleton.index("l_shoulder")
    clip.rot_l[:, 0] = turning(1.5, f)
    clip.rot_l[:, j] = turning(2.0, f, EX)
    state, joint_rot, joint_vel, _ = clip_on_character(clip, character)
    b = character.body_index("l_shoulder")
    assert torch.allclose(joint_rot[:, b - 1].double(), turning(2.0, f, EX), atol=1e-6)
    assert torch.allclose(joint_vel[1:-1, b - 1], torch.tensor([2.0, 0.0, 0.0]).expand(f - 2, 3), atol=5e-3)
    t = torch.arange(f, dtype=D) / FPS
    expected = torch.stack((2.0 * torch.cos(1.5 * t), 2.0 * torch.sin(1.5 * t), torch.full_like(t, 1.5)), -1)
    for name in ("l_shoulder", "l_elbow", "l_wrist"):  # the arm turns as one
        assert torch.allclose(state.ang[1:-1, character.body_index(name)].double(), expected[1:-1], atol=5e-3)
    assert torch.allclose(state.ang[:, character.body_index("r_shoulder")], torch.tensor([0.0, 0.0, 1.5]).expand(f, 3),
                          atol=1e-4)


def test_positions_and_rotations_are_the_skeletons_forward_kinematics(character: Character):
    """Reference positions and rotations are FK of the clip at each body's skeleton joint; joint_rot is local."""
    clip = synthetic_clip(frames=20)
    state, joint_rot, _, _ = clip_on_character(clip, character)
    pos, rot = forward_kinematics(clip.skeleton, clip.root_pos, clip.rot_l)
    idx = torch.tensor(character.skeleton_joints)
    assert torch.allclose(state.pos, pos[:, idx].float(), atol=1e-6)
    assert torch.allclose(state.rot.abs(), rot[:, idx].float().abs(), atol=1e-6)
    parents = torch.tensor(character.body_parents[1:])
    rebuilt = quat_mul(state.rot[:, parents], joint_rot)
    assert torch.allclose(rebuilt, state.rot[:, 1:], atol=1e-5)


def test_dropped_joint_rotation_still_counts():
    """A zero-offset joint that is not a body (CMU's LHipJoint) still turns the leg below it in the reference."""
    base = synthetic_skeleton()
    names = base.names[:5] + ["l_hipjoint"] + base.names[5:]
    parents = [-1 if p < 0 else names.index(base.names[p]) for p in base.parents]
    parents = parents[:5] + [0] + parents[5:]
    parents[names.index("l_hip")] = names.index("l_hipjoint")
    offsets = torch.cat((base.offsets[:5], torch.zeros(1, 3, dtype=D), base.offsets[5:]))
    ends = {names.index(base.names[j]): v for j, v in base.end_sites.items()}
    skel = Skeleton(names, parents, offsets, ["free"] + ["ball"] * 19, torch.zeros(20, 3, dtype=D), ends)
    ch = build_from_skeleton(skel, "hipjoint")
    assert "l_hipjoint" not in ch.body_names
    clip = still_clip(5, skel=skel)
    clip.rot_l[:, names.index("l_hipjoint")] = quat_from_axis_angle(EX, torch.tensor(math.pi / 2, dtype=D))
    state, joint_rot, _, _ = clip_on_character(clip, ch)
    # By hand: the hip turns x90 about the pelvis, so the knee, 0.42 m below the hip, is 0.42 m along +y.
    hip, knee = state.pos[0, ch.body_index("l_hip")], state.pos[0, ch.body_index("l_knee")]
    assert torch.allclose(knee - hip, torch.tensor([0.0, 0.42, 0.0]), atol=1e-6)
    assert torch.allclose(joint_rot[0, ch.body_index("l_hip") - 1].abs(),
                          torch.tensor([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0]), atol=1e-6)


def test_cyclic_clip_drops_last_frame_and_wraps_velocities(character: Character):
    """A cyclic clip moving at 1 m/s has clip_len = frames - 1, carry = the travel per cycle, and the
    constant velocity at the seam too (central differences wrap around)."""
    f = 31
    clip = still_clip(f, cyclic=True)
    clip.root_pos[:, 1] = -torch.arange(f, dtype=D) / FPS  # 1 m/s along -y; 0.5 m per cycle
    ref = build_reference([clip], character)
    assert int(ref.clip_len[0]) == f - 1 and ref.num_frames == f - 1 and bool(ref.cyclic[0])
    assert torch.allclose(ref.carry[0], torch.tensor([0.0, -0.5, 0.0]), atol=1e-6)
    assert torch.allclose(ref.state.vel, torch.tensor([0.0, -1.0, 0.0]).expand(f - 1, 19, 3), atol=1e-4)


def test_frame_index_loops_cyclic_and_clamps_others(character: Character):
    """Past its end a cyclic clip loops, shifting the root by carry per cycle; a non-cyclic one holds its last frame."""
    f = 31
    cyc = still_clip(f, cyclic=True)
    cyc.root_pos[:, 1] = -torch.arange(f, dtype=D) / FPS
    once = still_clip(12)
    ref = build_reference([once, cyc], character)
    assert ref.clip_start.tolist() == [0, 12] and ref.clip_len.tolist() == [12, 30]
    assert ref.weights.tolist() == [12.0, 30.0]  # frames per clip (per cycle) by default
    clip = torch.tensor([1, 1, 1, 1, 0, 0])
    t = torch.tensor([0, 29, 33, 61, 5, 40])
    row, shift = ref.frame_index(clip, t)
    assert row.tolist() == [12, 12 + 29, 12 + 3, 12 + 1, 5, 11]
    assert torch.allclose(shift[:, 1], torch.tensor([0.0, 0.0, -0.5, -1.0, 0.0, 0.0]))
    at = ref.lookup(clip, t)
    kin, jrot = at.kin, at.joint_rot
    assert torch.allclose(kin.pos[3], ref.state.pos[13] + torch.tensor([0.0, -1.0, 0.0]))  # two cycles on
    assert torch.equal(kin.rot[3], ref.state.rot[13]) and torch.equal(jrot[3], ref.joint_rot[13])
    # Looping is seamless: one frame past the last of a cycle is one step on from it.
    end = ref.lookup(torch.tensor([1, 1]), torch.tensor([29, 30])).kin
    step = end.pos[1, 0] - end.pos[0, 0]
    assert torch.allclose(step, torch.tensor([0.0, -1.0 / FPS, 0.0]), atol=1e-6)


def test_build_reference_needs_clips(character: Character):
    """build_reference refuses an empty list of clips."""
    with pytest.raises(ValueError, match="no clips"):
        build_reference([], character)


@pytest.mark.parametrize("motion", ["synthetic", "walk"])
def test_hinge_joints_turn_about_their_axis(motion: str, monkeypatch: pytest.MonkeyPatch, tmp_path):
    """On the DeepMimic humanoid, hinge joint rotations and velocities lie along the hinge axis (a
    synthetic motion, and the shared walk where it is)."""
    ch, ref = synthetic_deepmimic(tmp_path) if motion == "synthetic" else deepmimic_walk(monkeypatch)
    hinge = ch.hinge_mask
    axes = ch.hinge_axes[1:][hinge]  # [H, 3]
    rot = ref.joint_rot[:, hinge]
    assert torch.allclose(torch.linalg.cross(rot[..., 1:], axes.expand_as(rot[..., 1:]), dim=-1),
                          torch.zeros_like(rot[..., 1:]), atol=1e-6)
    vel = ref.joint_vel[:, hinge]
    assert torch.allclose(torch.linalg.cross(vel, axes.expand_as(vel), dim=-1), torch.zeros_like(vel), atol=1e-5)
    # Knees bend: the hinge angle is not always zero.
    assert float(rot[..., 1:].norm(dim=-1).max()) > 0.25


def test_only_is_one_clip_of_the_reference_as_views(character: Character):
    """``only(c)``: clip ``c``'s rows (its own start at 0, weight 1, its name and loop), sharing the
    reference's memory (no copy per clip)."""
    ref = build_reference([synthetic_clip(90), synthetic_clip(61, cyclic=True)], character, [3.0, 1.0])
    one = ref.only(1)
    start, n = int(ref.clip_start[1]), int(ref.clip_len[1])
    assert one.names == [ref.names[1]] and one.num_frames == n == 60
    assert one.clip_start.tolist() == [0] and one.clip_len.tolist() == [n] and one.cyclic.tolist() == [True]
    assert one.weights.tolist() == [1.0] and torch.equal(one.carry[0], ref.carry[1])
    assert torch.equal(one.state.pos, ref.state.pos[start:start + n])
    assert torch.equal(one.joint_rot, ref.joint_rot[start:start + n])
    assert one.state.pos.data_ptr() == ref.state.pos[start].data_ptr()
    a, b = one.lookup(torch.tensor([0]), torch.tensor([5])), ref.lookup(torch.tensor([1]), torch.tensor([5]))
    assert torch.equal(a.kin.pos, b.kin.pos) and torch.equal(a.joint_rot, b.joint_rot)


@pytest.mark.parametrize("which", ["synthetic", "hinged"])
def test_the_gyms_joint_targets_are_the_learners(which: str, character: Character, hinged_humanoid):
    """The joint rotations and velocities the gym builds PD targets from (the reference's, computed once
    in float64) are what the learner computes from the same kinematic states (``joint_targets`` on float32
    windows), hinges included: one rule, computed in one place."""
    ch, ref = (character, build_reference([synthetic_clip()], character)) if which == "synthetic" else hinged_humanoid
    rot, vel = joint_targets(ch, ref.state)
    assert torch.allclose(rot, ref.joint_rot, atol=1e-5) and torch.allclose(vel, ref.joint_vel, atol=1e-4)


def test_poses_one_at_a_time_give_the_clips_interior_frames(character: Character):
    """poses_on_character on the body poses of frames 10-15 of a clip gives clip_on_character's frames 11-14:
    the same positions, rotations, central-difference velocities and joint targets."""
    clip = synthetic_clip(30)
    state, joint_rot, joint_vel, _ = clip_on_character(clip, character)
    pos_w, rot_w = forward_kinematics(clip.skeleton, clip.root_pos.double(), clip.rot_l.double())
    idx = torch.tensor(character.skeleton_joints)
    frames = poses_on_character(pos_w[10:16, idx], rot_w[10:16, idx], clip.fps, character)
    assert frames.kin.pos.shape == (4, character.num_bodies, 3)
    for name in ("pos", "vel", "rot", "ang"):
        assert torch.allclose(getattr(frames.kin, name), getattr(state, name)[11:15], atol=1e-5), name
    assert torch.allclose(frames.joint_rot, joint_rot[11:15], atol=1e-5)
    assert torch.allclose(frames.joint_vel, joint_vel[11:15], atol=1e-4)

