"""The motion-matching controller on synthetic walks: it moves where the database's root motion takes it, its
poses are whole rotations that change smoothly across its jumps, and the scripted player is seeded."""

from __future__ import annotations

import torch
from conftest import synthetic_match_config, synthetic_walks

from supertrack.control.matcher import MotionMatcher, RandomPlayer, record
from supertrack.math.quat import quat_angle
from supertrack.mocap.skeleton import forward_kinematics

clips = synthetic_walks
SYNTHETIC = synthetic_match_config()


def test_the_character_walks_on_with_smooth_poses_across_jumps():
    """Asked to walk on along -Y at 1 m/s for 6 s: the character goes about 1 m a second along -Y, each root
    rotation and joint rotation is a unit quaternion, and no joint turns more than 0.15 rad between two frames,
    jumps included (inertialised); it searched every 10 frames and jumped at least once (the clips end)."""
    m = MotionMatcher(clips(), SYNTHETIC, search_every=10)
    start = m.origin.clone()
    vel = torch.tensor([0.0, -1.0], dtype=torch.float64)
    facing = torch.tensor(-torch.pi / 2, dtype=torch.float64)
    poses = [m.step(vel, facing) for _ in range(360)]
    root = torch.stack([p for p, _ in poses])
    rot = torch.stack([q for _, q in poses])
    assert torch.allclose(rot.norm(dim=-1), torch.ones(rot.shape[:2], dtype=torch.float64), atol=1e-6)
    travelled = root[-1] - start
    assert -7.0 < float(travelled[1]) < -5.0 and abs(float(travelled[0])) < 0.3
    assert float(quat_angle(rot[1:], rot[:-1]).max()) < 0.15
    assert m.jumps >= 1
    pos_w, _ = forward_kinematics(m.skeleton, root, rot)
    assert float(pos_w[:, :, 2].min()) > -0.1  # feet stay about the ground (the root height is the database's)


def test_the_scripted_player_is_seeded_and_a_recording_is_a_clip():
    a, b = RandomPlayer(seed=3), RandomPlayer(seed=3)
    first = [a() for _ in range(600)]
    assert all(torch.equal(x[0], y[0]) for x, y in zip(first, [b() for _ in range(600)], strict=True))
    assert len({round(float(v.norm()), 3) for v, _ in first}) >= 2  # it changes speed within 10 s
    clip = record(MotionMatcher(clips(), SYNTHETIC), 2.0, RandomPlayer(seed=1))
    assert clip.num_frames == 120 and clip.fps == 60.0 and clip.skeleton.names == clips()[0].skeleton.names
    assert clip.rot_l.shape == (120, clip.skeleton.num_joints, 4) and not clip.cyclic


def test_control_record_writes_a_bvh_that_train_takes(tmp_path, capsys):
    """`control record` on a database of BVH takes writes the player's recording as a BVH that loads as a 60 Hz
    clip of the same skeleton; --joints names the hips and feet of another skeleton, and a wrong count of names
    is one error line."""
    from supertrack.cli import main
    from supertrack.mocap.bvh import write_bvh
    from supertrack.mocap.database import load_database

    takes = [write_bvh(c, tmp_path / f"{c.name}.bvh") for c in clips()]
    out = tmp_path / "rec.bvh"
    joints = "pelvis,l_hip,r_hip,l_ankle,r_ankle"
    assert main(["control", "record", "--data", str(tmp_path / "*.bvh"), "--minutes", "0.05", "--joints", joints,
                 "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    rec = load_database(str(out), progress=lambda m: None).clips[0]
    assert rec.num_frames == 180 and rec.fps == 60.0
    assert sorted(rec.skeleton.names) == sorted(load_database(str(takes[0]), progress=lambda m: None)
                                                .clips[0].skeleton.names)
    assert main(["control", "record", "--data", str(takes[0]), "--joints", "pelvis", "--out", str(out)]) == 2
    assert "give five names" in capsys.readouterr().err
