"""The motion-matching feature database: features of a known straight walk, invariance to where the walk is on
the ground and which way it faces, and search finding a frame from its own features."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from conftest import synthetic_clip, synthetic_match_config

from supertrack.control.features import FUTURE, GROUPS, MatchConfig, MatchDatabase, clip_features
from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_from_axis_angle, quat_mul, quat_rotate

SYNTHETIC = synthetic_match_config()


def slices() -> dict[str, slice]:
    out, at = {}, 0
    for name, width in GROUPS.items():
        out[name] = slice(at, at + width)
        at += width
    return out


def test_a_straight_walk_has_its_trajectory_ahead():
    """The synthetic clip walks along -Y at 1 m/s facing -Y: in its ground frame (x forward) the trajectory 20, 40
    and 60 frames on is 1/3, 2/3 and 1 m straight ahead, facing ahead, and the hips move forward at 1 m/s; the
    last 60 frames cannot be matched."""
    clip = synthetic_clip(180)
    feats, ok = clip_features(clip, SYNTHETIC)
    s = slices()
    assert feats.shape == (180, sum(GROUPS.values())) and int(ok.sum()) == 180 - max(FUTURE)
    traj = feats[:100, s["traj_pos"]].reshape(-1, 3, 2)
    expected = torch.tensor([[k / 60, 0.0] for k in FUTURE])
    assert torch.allclose(traj, expected.expand_as(traj), atol=1e-4)
    direction = feats[:100, s["traj_dir"]].reshape(-1, 3, 2)
    assert torch.allclose(direction, torch.tensor([1.0, 0.0]).expand_as(direction), atol=1e-4)
    hip = feats[1:100, s["hip_vel"]]
    assert torch.allclose(hip[:, 0], torch.ones(99), atol=1e-3) and hip[:, 1].abs().max() < 1e-4
    feet = feats[:100, s["foot_pos"]].reshape(-1, 2, 3)
    assert (feet[:, 0, 1] > 0.05).all() and (feet[:, 1, 1] < -0.05).all()  # left foot on the left (+y), right on -y


def test_features_do_not_depend_on_where_the_walk_is_or_which_way_it_faces():
    clip = synthetic_clip(120)
    turn = quat_from_axis_angle(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.tensor(0.7 * math.pi,
                                                                                                  dtype=torch.float64))
    moved = dataclasses.replace(
        clip, root_pos=quat_rotate(turn.expand(120, 4), clip.root_pos) + torch.tensor([3.0, -2.0, 0.0],
                                                                                      dtype=torch.float64),
        rot_l=torch.cat([quat_mul(turn.expand(120, 4), clip.rot_l[:, 0])[:, None], clip.rot_l[:, 1:]], dim=1))
    a, _ = clip_features(clip, SYNTHETIC)
    b, _ = clip_features(moved, SYNTHETIC)
    assert torch.allclose(a, b, atol=1e-4)


def test_search_finds_a_frame_from_its_own_features_and_groups_are_weighted():
    """Each scaled group spreads as its weight (one scale a group); a query of a row's raw features finds that
    row at cost 0, and a nearby frame's features find a nearby frame."""
    clips = [synthetic_clip(150), dataclasses.replace(synthetic_clip(130), name="second")]
    db = MatchDatabase.build(clips, SYNTHETIC)
    assert len(db.features) == (150 - 60) + (130 - 60)
    for name in ("foot_pos", "foot_vel", "hip_vel"):
        assert float(db.features[:, slices()[name]].std(0).mean()) == pytest.approx(SYNTHETIC.weights[name], rel=1e-4)
    for name in ("traj_pos", "traj_dir"):  # a steady straight walk: the same trajectory at every frame
        assert float(db.features[:, slices()[name]].abs().max()) < 1e-3
    raw, _ = clip_features(clips[1], SYNTHETIC)
    clip, frame, cost = db.search(raw[37])
    assert frame == 37 and cost < 1e-8 and clip in (0, 1)  # the two clips are the same motion up to frame 69
    assert abs(db.search(raw[37] + 1e-3)[1] - 37) <= 1


def test_a_skeleton_without_the_named_joints_is_a_clear_error():
    with pytest.raises(SupertrackError, match="needs the hips and feet joints.*unknown joint 'Hips'"):
        clip_features(synthetic_clip(100), MatchConfig())
