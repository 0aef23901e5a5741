"""Tests of the batched forward kinematics and its inverse against MuJoCo itself."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from conftest import SHARED_DATA, synthetic_clip, synthetic_deepmimic

from supertrack.character.character import Character
from supertrack.character.from_skeleton import build_from_skeleton
from supertrack.character.kinematics import JointLayout, Kinematics
from supertrack.character.reference import build_reference
from supertrack.character.registry import get_character
from supertrack.math.quat import quat_angle, quat_conj, quat_diff_rotvec, quat_mul, quat_rotate_inv
from supertrack.mocap.database import load_database
from supertrack.state import BodyState

D = torch.float64


def synthetic_character() -> Character:
    """The character of the synthetic skeleton (every joint kept, so body offsets are the skeleton's)."""
    clip = synthetic_clip()
    return build_from_skeleton(clip.skeleton, "syn", [clip])


def deepmimic_character(monkeypatch: pytest.MonkeyPatch) -> Character:
    """The DeepMimic humanoid (with hinge knees and elbows) from the shared data."""
    if not SHARED_DATA.exists():
        pytest.skip("needs the shared motion data")
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(SHARED_DATA / "deepmimic"))
    return get_character("deepmimic_humanoid", load_database("deepmimic:walk", progress=lambda _: None))


CHARACTERS = {"synthetic": lambda *_: synthetic_character(), "deepmimic": lambda mp, _: deepmimic_character(mp),
              "deepmimic_synthetic": lambda _, tmp: synthetic_deepmimic(tmp)[0]}


@pytest.fixture(params=list(CHARACTERS))
def character(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch, tmp_path) -> Character:
    """Each test character in turn (the DeepMimic humanoid's hinges also on a bare clone)."""
    return CHARACTERS[request.param](monkeypatch, tmp_path)


def random_coordinates(m: mujoco.MjModel, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random ``qpos [n, nq]`` (unit quaternions, hinge angles in (-2, 2)) and ``qvel [n, nv]``."""
    rng = np.random.default_rng(seed)
    qpos = np.zeros((n, m.nq))
    free, ball = int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_BALL)
    for j in range(m.njnt):
        a, kind = int(m.jnt_qposadr[j]), int(m.jnt_type[j])
        if kind == free:
            qpos[:, a : a + 3] = rng.normal(size=(n, 3))
            a += 3
        if kind in (free, ball):
            q = rng.normal(size=(n, 4))
            qpos[:, a : a + 4] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        else:
            qpos[:, a] = rng.uniform(-2.0, 2.0, size=n)
    return qpos, rng.normal(size=(n, m.nv))


def aligned(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` with each quaternion's sign flipped to agree with ``b`` (the same rotations)."""
    return torch.where((a * b).sum(-1, keepdim=True) < 0, -a, a)


def states(kin: Kinematics, qpos: np.ndarray, qvel: np.ndarray) -> BodyState:
    """Kinematics.body_states on numpy arrays (float64)."""
    return kin.body_states(torch.tensor(qpos), torch.tensor(qvel))


def test_layout_matches_mujoco(character: Character):
    """JointLayout's qpos/qvel addresses and sizes are MuJoCo's jnt_qposadr / jnt_dofadr / nq / nv."""
    m = mujoco.MjModel.from_xml_string(character.mjcf)
    lay = JointLayout.of(character)
    assert lay.qpos_adr == list(m.jnt_qposadr) and lay.qvel_adr == list(m.jnt_dofadr)
    assert (lay.nq, lay.nv) == (m.nq, m.nv)


def test_positions_and_rotations_match_mujoco(character: Character):
    """body_states' positions and rotations equal MuJoCo's xpos / xquat after mj_kinematics, for random qpos."""
    m = mujoco.MjModel.from_xml_string(character.mjcf)
    d = mujoco.MjData(m)
    qpos, qvel = random_coordinates(m, 6)
    s = states(Kinematics(character), qpos, qvel)
    assert s.pos.shape == (6, character.num_bodies, 3) and s.rot.shape == (6, character.num_bodies, 4)
    for i in range(6):
        d.qpos[:] = qpos[i]
        mujoco.mj_kinematics(m, d)
        assert np.allclose(s.pos[i].numpy(), d.xpos[1:], atol=1e-6)
        assert float(quat_angle(s.rot[i], torch.tensor(d.xquat[1:])).max()) < 1e-6


def test_angular_velocities_match_mujoco(character: Character):
    """body_states' angular velocities equal the angular part of mj_objectVelocity (world frame)."""
    m = mujoco.MjModel.from_xml_string(character.mjcf)
    d = mujoco.MjData(m)
    qpos, qvel = random_coordinates(m, 4, seed=1)
    s = states(Kinematics(character), qpos, qvel)
    res = np.zeros(6)
    for i in range(4):
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_forward(m, d)
        for b in range(character.num_bodies):
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b + 1, res, 0)  # [ang, lin], world
            assert np.allclose(s.ang[i, b].numpy(), res[:3], atol=1e-9)
            # MuJoCo's linear part is at the body's centre of mass (xipos); moved to the origin it agrees.
            lin_origin = res[3:] + np.cross(res[:3], d.xpos[b + 1] - d.xipos[b + 1])
            assert np.allclose(s.vel[i, b].numpy(), lin_origin, atol=1e-6)


def test_velocities_match_finite_differences(character: Character):
    """Linear and angular velocities are the central differences of positions and rotations under
    mj_integratePos with a tiny step."""
    m = mujoco.MjModel.from_xml_string(character.mjcf)
    qpos, qvel = random_coordinates(m, 4, seed=2)
    kin = Kinematics(character)
    h = 1e-5
    ahead, behind = qpos.copy(), qpos.copy()
    for i in range(4):
        mujoco.mj_integratePos(m, ahead[i], qvel[i], h)
        mujoco.mj_integratePos(m, behind[i], qvel[i], -h)
    s, s_a, s_b = states(kin, qpos, qvel), states(kin, ahead, qvel), states(kin, behind, qvel)
    assert torch.allclose(s.vel, (s_a.pos - s_b.pos) / (2 * h), atol=1e-6)
    assert torch.allclose(s.ang, quat_diff_rotvec(s_a.rot, s_b.rot) / (2 * h), atol=1e-6)


def test_joint_coordinates_invert_body_states(character: Character):
    """Joint rotations and velocities read back from body_states give the same qpos (up to quaternion sign) and qvel."""
    m = mujoco.MjModel.from_xml_string(character.mjcf)
    qpos, qvel = random_coordinates(m, 5, seed=3)
    kin = Kinematics(character)
    s = states(kin, qpos, qvel)
    parents = torch.tensor(character.body_parents[1:])
    joint_rot = quat_mul(quat_conj(s.rot[:, parents]), s.rot[:, 1:])  # [N, J, 4]
    joint_vel = quat_rotate_inv(s.rot[:, 1:], s.ang[:, 1:] - s.ang[:, parents])  # [N, J, 3], child frame
    qpos2, qvel2 = kin.joint_coordinates(s[:, 0], joint_rot, joint_vel)
    assert torch.allclose(qvel2, torch.tensor(qvel), atol=1e-9)
    lay = kin.layout
    for b, dof in enumerate(character.joint_dofs):
        a = lay.qpos_adr[b]
        if dof == "hinge":
            assert torch.allclose(qpos2[:, a], torch.tensor(qpos[:, a]), atol=1e-9)
        else:
            q0 = 3 if dof == "free" else 0
            assert torch.allclose(qpos2[:, a : a + q0], torch.tensor(qpos[:, a : a + q0]))
            got, want = qpos2[:, a + q0 : a + q0 + 4], torch.tensor(qpos[:, a + q0 : a + q0 + 4])
            assert float(quat_angle(got, want).max()) < 1e-6


def test_reference_pose_round_trip_synthetic():
    """Putting the synthetic character in a reference pose puts every body exactly where the reference has it
    (no joint is dropped, so the rigid offsets are the skeleton's), with the reference's angular velocities."""
    clip = synthetic_clip()
    ch = build_from_skeleton(clip.skeleton, "syn", [clip])
    ref = build_reference([clip], ch)
    kin = Kinematics(ch)
    k = ref.state.map(lambda t: t.double())
    qpos, qvel = kin.joint_coordinates(k[:, 0], ref.joint_rot.double(), ref.joint_vel.double())
    s = kin.body_states(qpos, qvel)
    assert torch.allclose(s.pos, k.pos, atol=1e-5)
    assert torch.allclose(aligned(s.rot, k.rot), k.rot, atol=1e-6)  # float32 reference
    assert torch.allclose(s.ang, k.ang, atol=1e-4)
    # Linear velocities: rigid-body velocities versus central differences of positions, O(dt^2) apart
    # inside the clip (5 mm/s here); the two end frames use one-sided differences, O(dt).
    assert float((s.vel - k.vel)[1:-1].norm(dim=-1).max()) < 0.01
    assert float((s.vel - k.vel).norm(dim=-1).max()) < 0.15
    assert torch.allclose(s.vel[:, 0], k.vel[:, 0])  # the root's own velocity is passed through


@pytest.mark.parametrize("motion", ["synthetic", "walk"])
def test_reference_pose_round_trip_deepmimic(motion: str, monkeypatch: pytest.MonkeyPatch, tmp_path):
    """The DeepMimic humanoid put in its reference poses has its bodies at the reference positions (hinges
    included): a synthetic motion, and the shared walk where it is."""
    if motion == "synthetic":
        ch, ref = synthetic_deepmimic(tmp_path)
    else:
        ch = deepmimic_character(monkeypatch)
        ref = build_reference(load_database("deepmimic:walk", progress=lambda _: None).clips, ch)
    kin = Kinematics(ch)
    k = ref.state.map(lambda t: t.double())
    qpos, qvel = kin.joint_coordinates(k[:, 0], ref.joint_rot.double(), ref.joint_vel.double())
    s = kin.body_states(qpos, qvel)
    assert torch.allclose(s.pos, k.pos, atol=1e-5)
    assert torch.allclose(aligned(s.rot, k.rot), k.rot, atol=1e-6)
