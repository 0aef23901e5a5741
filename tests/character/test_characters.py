"""One test that builds every registered character, steps it in MuJoCo and checks sizes and NaNs,
plus the registry's choices and the DeepMimic humanoid's own layout."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import SHARED_DATA, synthetic_clip, write_synthetic_deepmimic

from supertrack.character.character import Character
from supertrack.character.kinematics import JointLayout, Kinematics
from supertrack.character.reference import build_reference
from supertrack.character.registry import CHARACTERS, get_character
from supertrack.errors import SupertrackError
from supertrack.mocap.database import Database, load_database

STEPS = 240  # one second at 240 Hz
JOINT_TYPES = {"free": mujoco.mjtJoint.mjJNT_FREE, "ball": mujoco.mjtJoint.mjJNT_BALL,
               "hinge": mujoco.mjtJoint.mjJNT_HINGE}


def synthetic_database() -> Database:
    """A BVH-kind database holding the synthetic walk."""
    clip = synthetic_clip(frames=60)
    return Database([clip], [clip.duration], [{"bvh", clip.name}], kind="bvh")


def synthetic_deepmimic_database(tmp_path: Path) -> Database:
    """The synthetic DeepMimic motion (hinge knees and elbows) on the embedded humanoid3d character."""
    return load_database(str(write_synthetic_deepmimic(tmp_path)), progress=lambda _: None)


def deepmimic_database(monkeypatch: pytest.MonkeyPatch, _=None) -> Database:
    """deepmimic:walk from the shared data (never downloaded)."""
    if not SHARED_DATA.exists():
        pytest.skip("needs the shared motion data")
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(SHARED_DATA / "deepmimic"))
    return load_database("deepmimic:walk", progress=lambda _: None)


def cmu_database(monkeypatch: pytest.MonkeyPatch, _=None) -> Database:
    """CMU 131_01 (a real BVH skeleton with dropped joints) from the shared data."""
    if not SHARED_DATA.exists():
        pytest.skip("needs the shared motion data")
    return load_database(str(SHARED_DATA / "cmu" / "131_01.bvh"), progress=lambda _: None)


# Every registered character with the databases it is tested on.
CASES: dict[str, dict[str, Callable[[pytest.MonkeyPatch, Path], Database]]] = {
    "deepmimic_humanoid": {"deepmimic_synthetic": lambda _, tmp: synthetic_deepmimic_database(tmp),
                           "deepmimic_walk": deepmimic_database},
    "from_skeleton": {"synthetic": lambda *_: synthetic_database(), "cmu_131_01": cmu_database},
}


def test_every_registered_character_has_a_case():
    """Each name in registry.CHARACTERS is covered by the build-and-step test below."""
    assert set(CHARACTERS) == set(CASES)


def lifted_reference_pose(character: Character, db: Database, model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """``qpos``, ``qvel`` of reference frame 0, raised so that every geom's bounding sphere clears the floor."""
    ref = build_reference(db.clips, character)
    kin = Kinematics(character)
    qpos, qvel = kin.joint_coordinates(ref.state[:1, 0].map(lambda t: t.double()), ref.joint_rot[:1].double(),
                                       ref.joint_vel[:1].double())
    qpos, qvel = qpos[0].numpy(), qvel[0].numpy()
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(model, d)
    body = model.geom_bodyid > 0
    qpos[2] += max(0.0, -float((d.geom_xpos[body, 2] - model.geom_rbound[body]).min())) + 0.01
    return qpos, qvel


@pytest.mark.parametrize("name, case", [(n, c) for n, cs in CASES.items() for c in cs],
                         ids=[f"{n}-{c}" for n, cs in CASES.items() for c in cs])
def test_build_and_step_every_character(name: str, case: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """Every registered character builds, has sizes that agree with MuJoCo, and holds a reference pose
    under its own PD springs for 240 physics steps without NaNs or blowing up."""
    db = CASES[name][case](monkeypatch, tmp_path)
    ch = CHARACTERS[name](db)
    m = mujoco.MjModel.from_xml_string(ch.mjcf)
    lay = JointLayout.of(ch)
    sizes = {"free": (7, 6), "ball": (4, 3), "hinge": (1, 1)}
    assert m.nbody - 1 == ch.num_bodies == len(ch.body_parents) == len(ch.skeleton_joints)
    assert m.njnt == ch.num_bodies and ch.num_joints == ch.num_bodies - 1
    assert m.nq == lay.nq == sum(sizes[d][0] for d in ch.joint_dofs)
    assert m.nv == lay.nv == sum(sizes[d][1] for d in ch.joint_dofs)
    assert [m.body(b + 1).name for b in range(ch.num_bodies)] == ch.body_names
    assert [int(m.jnt_type[j]) for j in range(m.njnt)] == [int(JOINT_TYPES[d]) for d in ch.joint_dofs]
    assert list(m.jnt_qposadr) == lay.qpos_adr and list(m.jnt_dofadr) == lay.qvel_adr
    assert np.allclose(m.body_pos[2:], ch.body_pos[1:].numpy(), atol=1e-5)
    for b, d in enumerate(ch.joint_dofs):
        if d == "hinge":
            assert np.allclose(m.jnt_axis[b], ch.hinge_axes[b].numpy(), atol=1e-6)
    assert math.isclose(float(m.body_subtreemass[1]), ch.mass, rel_tol=1e-4)
    assert ch.hinge_mask.shape == (ch.num_joints,)

    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = lifted_reference_pose(ch, db, m)
    m.qpos_spring[7:] = d.qpos[7:]  # PD targets: hold the reference pose
    for _ in range(STEPS):
        mujoco.mj_step(m, d)
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all() and np.isfinite(d.xpos).all()
    assert float(np.abs(d.qvel).max()) < 100.0
    assert float(d.xpos[1:, 2].min()) > -0.05  # nothing sank through the floor


def test_auto_picks_character_by_data_kind():
    """'auto' builds a skeleton character for BVH data (named after the clip)."""
    ch = get_character("auto", synthetic_database())
    assert ch.name == "skeleton:synthetic" and ch.num_bodies == 19


def test_unknown_character_lists_the_known_ones():
    """An unknown character name raises SupertrackError naming 'auto' and every registered character."""
    with pytest.raises(SupertrackError, match="known") as err:
        get_character("robot", synthetic_database())
    for name in ("auto", *CHARACTERS):
        assert name in str(err.value)


def test_deepmimic_humanoid_needs_deepmimic_data():
    """Asking for the DeepMimic humanoid on BVH data is a clear SupertrackError."""
    with pytest.raises(SupertrackError, match="DeepMimic data"):
        get_character("deepmimic_humanoid", synthetic_database())


def test_deepmimic_humanoid_layout(tmp_path: Path):
    """The humanoid has 13 bodies (wrists folded into the forearms), hinge knees and elbows, 45 kg, head 'neck'."""
    db = synthetic_deepmimic_database(tmp_path)
    ch = get_character("auto", db)
    assert ch.name == "deepmimic_humanoid" and ch.num_bodies == 13
    assert "right_wrist" not in ch.body_names and "left_wrist" not in ch.body_names
    hinges = {n for n, d in zip(ch.body_names, ch.joint_dofs, strict=True) if d == "hinge"}
    assert hinges == {"right_knee", "left_knee", "right_elbow", "left_elbow"}
    assert ch.body_names[ch.head] == "neck" and ch.mass == 45.0
    m = mujoco.MjModel.from_xml_string(ch.mjcf)
    elbow = m.body("right_elbow").id
    assert int((m.geom_bodyid == elbow).sum()) == 2  # forearm and hand
    # The file's revolute axis is z in Y-up, which is -y in Z-up.
    assert np.allclose(ch.hinge_axes[ch.body_index("left_knee")].numpy(), [0.0, -1.0, 0.0], atol=1e-6)


def test_describe_counts_what_the_builder_made(character):
    """describe(): kept and dropped joints partition the skeleton; the shapes are the MJCF's geoms."""
    import mujoco
    from conftest import synthetic_skeleton

    from supertrack.character.registry import describe

    names = synthetic_skeleton().names
    d = describe(character, names)
    assert d["bodies"] == character.num_bodies and d["joints"] == character.num_joints
    assert set(d["dropped"]) == set(names) - set(character.body_names)
    assert d["skeleton_joints"] == len(names) and d["bodies"] + len(d["dropped"]) == len(names)
    model = mujoco.MjModel.from_xml_string(character.mjcf)
    assert sum(d["shapes"].values()) == int((model.geom_bodyid > 0).sum())
    assert abs(d["mass_kg"] - float(model.body_mass.sum())) < 0.01 and d["mass_kg"] > 0
