"""Offscreen rendering: frames show something, and the encoded files decode."""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from supertrack.character.from_skeleton import build_from_skeleton
from supertrack.character.kinematics import Kinematics
from supertrack.character.reference import build_reference
from supertrack.errors import SupertrackError
from supertrack.viz.render import Scene, follow_step, viz_mjcf, write_video


@pytest.fixture
def scene_parts(clip):
    character = build_from_skeleton(clip.skeleton, "synthetic", [clip])
    return character, build_reference([clip], character)


def test_viz_model_adds_one_mocap_puppet_body_per_body(scene_parts):
    """The viz MJCF holds the character plus a mocap copy of each of its bodies per puppet colour."""
    import mujoco

    character, _ = scene_parts
    m = mujoco.MjModel.from_xml_string(viz_mjcf(character, [(0, 0, 1, 0.3), (1, 0, 0, 0.3)]))
    assert m.nmocap == 2 * character.num_bodies
    assert m.nbody - 1 == 3 * character.num_bodies


def _frames(character, ref, n: int) -> list[np.ndarray]:
    kin = Kinematics(character)
    qpos, _ = kin.joint_coordinates(ref.state[:n, 0].map(torch.Tensor.double), ref.joint_rot[:n].double(),
                                    ref.joint_vel[:n].double())
    scene = Scene(character, 1, 160, 120)
    out = []
    for f in range(n):
        scene.set_puppet(0, ref.state[f])
        out.append(scene.frame(qpos[f].numpy(), f"t = {f / 60:.2f} s"))
    scene.close()
    return out


def test_the_follow_camera_keeps_up_with_a_walk_and_is_on_a_far_moment():
    """A walker at 1.3 m/s drawn 30 times a second: after 3 s the camera is on it within 5 mm (an
    average of 0.9 x the frame before and 0.1 x the target trailed it by 0.39 m). 3.5 s after the frame before
    (a strip's next moment) it is on the target; a still target keeps it still; time must move forward."""
    v, dt = np.array([1.3, 0.0]), 1 / 30
    lookat, vel = np.zeros(2), np.zeros(2)
    for k in range(1, 91):
        lookat, vel = follow_step(lookat, vel, v * k * dt, dt)
    assert np.abs(lookat - v * 90 * dt).max() < 5e-3
    far, _ = follow_step(np.zeros(2), np.zeros(2), np.array([4.0, -2.0]), 3.5)
    np.testing.assert_allclose(far, [4.0, -2.0], atol=1e-4)
    still, still_vel = follow_step(np.array([1.0, 2.0]), np.zeros(2), np.array([1.0, 2.0]), dt)
    np.testing.assert_allclose(still, [1.0, 2.0])
    np.testing.assert_allclose(still_vel, 0.0)
    with pytest.raises(ValueError, match="dt must be positive"):
        follow_step(lookat, vel, lookat, 0.0)


def test_a_strips_moments_are_centred_on_the_character(scene_parts):
    """Frames seconds apart with the character 3 m further on (``render --at 1,4``): the camera looks at
    its root in both, not at a point still trailing from the first."""
    character, ref = scene_parts
    kin = Kinematics(character)
    qpos, _ = kin.joint_coordinates(ref.state[:1, 0].map(torch.Tensor.double), ref.joint_rot[:1].double(),
                                    ref.joint_vel[:1].double())
    scene = Scene(character, 1, 160, 120)
    q = qpos[0].numpy().copy()
    scene.frame(q, t=1.0)
    np.testing.assert_allclose(scene.camera.lookat[:2], scene.data.xpos[1][:2], atol=1e-6)
    q[0] += 3.0
    scene.frame(q, t=4.0)
    np.testing.assert_allclose(scene.camera.lookat[:2], scene.data.xpos[1][:2], atol=1e-3)
    scene.close()


def test_frames_are_rgb_and_not_blank(scene_parts):
    """A rendered frame is [H, W, 3] uint8 and shows more than one colour."""
    frames = _frames(*scene_parts, 2)
    assert frames[0].shape == (120, 160, 3) and frames[0].dtype == np.uint8
    assert frames[0].reshape(-1, 3).std(0).max() > 5


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_files_decode_with_every_frame(scene_parts, tmp_path, suffix):
    """An encoded .mp4 or .gif decodes back to as many frames of the same size."""
    frames = _frames(*scene_parts, 6)
    path = write_video(frames, tmp_path / f"clip{suffix}", fps=30)
    decoded = [f for f in imageio.get_reader(path)]  # iterate: the ffmpeg reader's length is not known
    assert len(decoded) == 6
    assert decoded[0].shape[:2] == (120, 160)


def test_unknown_video_suffix_is_a_clear_error(tmp_path):
    """Only .mp4 and .gif are written; anything else is a SupertrackError."""
    with pytest.raises(SupertrackError, match="mp4 or .gif"):
        write_video([np.zeros((8, 8, 3), np.uint8)], tmp_path / "x.avi", fps=30)


def test_the_world_model_view_rolls_out_64_frames_and_more(scene_parts, tmp_path):
    """render-world-model --frames 64 (issue 13's long windows): the open-loop prediction beside the simulation, one
    video frame per predicted frame and the start; the .png strip picks four moments of it."""
    from supertrack.eval.run import Run
    from supertrack.learn.config import preset
    from supertrack.learn.features import fit_stats
    from supertrack.learn.networks import NetConfig
    from supertrack.learn.trainer import build_models
    from supertrack.viz.video import render_world_model

    character, ref = scene_parts
    cfg = preset("cpu")
    cfg.policy.net = cfg.world_model.net = NetConfig(2, 32)
    cfg.gym.compile = False
    torch.manual_seed(0)
    run = Run(tmp_path, cfg, character, ref, build_models(cfg, character, fit_stats(ref, character)), 0, 0)
    path = render_world_model(run, tmp_path / "wm.gif", frames_ahead=64, warmup_s=0.1, width=96, height=72)
    assert len([f for f in imageio.get_reader(path)]) == 65
    strip = imageio.imread(render_world_model(run, tmp_path / "wm.png", frames_ahead=64, warmup_s=0.1, width=96,
                                              height=72))
    assert strip.shape[:2] == (72, 4 * 96)


def test_a_strip_of_the_tracking_shows_the_moments_asked(untrained_run, tmp_path, monkeypatch):
    """render --out X.png: one frame a moment, side by side in the order asked, each after the control step that ends
    nearest it (1.02 s at 60 Hz: the 61st); four moments evenly to --seconds by default; a moment at 0 s or before is a
    clear error; the ghost on the character or in the world, and no other place."""
    from supertrack.viz import video
    from supertrack.viz.video import render_tracking, strip_steps

    assert strip_steps([1.02, 0.5], 10.0, 60.0) == [60, 29]
    assert strip_steps(None, 2.0, 60.0) == [29, 59, 89, 119]
    with pytest.raises(SupertrackError, match="after 0 s"):
        strip_steps([0.0], 2.0, 60.0)
    path = render_tracking(untrained_run, tmp_path / "strip.png", at=[0.05, 0.3], width=160, height=120)
    img = imageio.imread(path)
    assert img.shape == (120, 320, 3)
    left, right = img[:, :160].astype(int), img[:, 160:].astype(int)
    assert np.abs(left - right).mean() > 0.5, "the two moments look the same"
    places, video_placed = [], video.placed

    def placed(ref, sim, place):  # the video's own, noting the place asked
        places.append(place)
        return video_placed(ref, sim, place)

    monkeypatch.setattr(video, "placed", placed)
    world = imageio.imread(render_tracking(untrained_run, tmp_path / "world.png", at=[0.05, 0.3], width=160,
                                           height=120, ghost="world"))
    assert world.shape == img.shape and places == ["world", "world"]
    backwards = imageio.imread(render_tracking(untrained_run, tmp_path / "back.png", at=[0.3, 0.05], width=160,
                                               height=120)).astype(int)
    assert np.array_equal(backwards[:, :160], right) and np.array_equal(backwards[:, 160:], left)
    with pytest.raises(SupertrackError, match="ghost place 'beside'"):
        render_tracking(untrained_run, tmp_path / "bad.png", ghost="beside")


def test_a_render_starts_at_the_second_asked(untrained_run, tmp_path):
    """render --start S: the character starts in the reference pose of the clip's second S (frame 60 S), so a strip
    from 0.5 s is not the strip from 0 s; a second the clip does not have (the last frame has no next one) is refused,
    naming the clip's range."""
    from supertrack.viz.video import render_tracking, start_frame

    ref = untrained_run.reference
    last_s = (int(ref.clip_len[0]) - 2) / ref.fps
    assert start_frame(untrained_run, 0, 0.5) == 30
    assert start_frame(untrained_run, 0, last_s) == int(ref.clip_len[0]) - 2
    for bad in (-0.1, last_s + 0.1):
        with pytest.raises(SupertrackError, match=rf"--start {bad:g}: clip '{ref.names[0]}' starts from 0 to"):
            start_frame(untrained_run, 0, bad)
    early = imageio.imread(render_tracking(untrained_run, tmp_path / "a.png", at=[0.05], width=160, height=120))
    later = imageio.imread(render_tracking(untrained_run, tmp_path / "b.png", at=[0.05], width=160, height=120,
                                           start_s=0.5))
    assert np.abs(early.astype(int) - later.astype(int)).mean() > 0.5, "a start at 0.5 s looks like one at 0 s"


def test_a_video_of_the_steered_character(untrained_run, tmp_path):
    """render --control: the character tracks a motion-matching controller that a player drives (here one that
    asks to walk on along -Y), a video frame every other control step, and the controller moves as asked."""
    from conftest import synthetic_match_config, synthetic_walks

    from supertrack.control.live import SteeredCharacter
    from supertrack.control.matcher import MotionMatcher
    from supertrack.viz.video import render_steered

    live = SteeredCharacter(untrained_run, MotionMatcher(synthetic_walks(), synthetic_match_config()))
    start = live.reference.matcher.origin.clone()
    want = torch.tensor([0.0, -1.0], dtype=torch.float64), torch.tensor(-np.pi / 2, dtype=torch.float64)
    path = render_steered(live, tmp_path / "steer.gif", 0.5, lambda: want, width=160, height=120)
    assert len([f for f in imageio.get_reader(path)]) == 15
    moved = live.reference.matcher.origin - start
    assert float(moved[1]) == pytest.approx(-0.5, abs=0.2)
    assert torch.equal(live.reference.desired_vel, want[0])
