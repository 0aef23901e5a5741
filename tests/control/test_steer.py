"""The motion-matching controller as a live reference: its frames are the controller's poses on the character,
one frame after another without seams; the steered character starts (and restarts) in the controller's pose and
tracks its frames; on the page a key press turns the controller's desired direction."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from conftest import CHROMIUM, free_port, viewer_page
from test_match_features import SYNTHETIC
from test_matcher import clips

from supertrack.character.from_skeleton import build_from_skeleton
from supertrack.control.live import RUN_SPEED, WALK_SPEED, ControlledReference, SteeredCharacter, follow_fraction
from supertrack.control.matcher import MotionMatcher
from supertrack.errors import SupertrackError


def _matcher() -> MotionMatcher:
    return MotionMatcher(clips(), SYNTHETIC, search_every=10)


def test_the_reference_runs_on_the_controllers_poses_without_seams():
    """``now`` and ``next`` are batch-1 frames of every body; after advance() the new ``now`` is the old ``next``
    (the same poses and the same central-difference velocities); walking along -Y at 1 m/s, the root's
    velocity is about that; the stick sets the desired velocity (walk or run speed) and facing, and a zero
    stick stops without turning."""
    character = build_from_skeleton(clips()[0].skeleton, "synthetic", clips())
    ref = ControlledReference(_matcher(), character)
    b = character.num_bodies
    assert ref.now.kin.pos.shape == (1, b, 3) and ref.next.joint_rot.shape == (1, character.num_joints, 4)
    ref.steer(torch.tensor([0.0, -1.0]))
    assert torch.allclose(ref.desired_vel, torch.tensor([0.0, -WALK_SPEED], dtype=torch.float64))
    assert float(ref.desired_facing) == pytest.approx(-np.pi / 2)
    for _ in range(120):
        before = ref.next
        ref.advance()
        for name in ("pos", "vel", "rot", "ang"):
            assert torch.allclose(getattr(ref.now.kin, name), getattr(before.kin, name), atol=1e-6)
        assert torch.allclose(ref.now.joint_vel, before.joint_vel, atol=1e-5)
    root_vel = ref.now.kin.vel[0, 0]
    assert float(root_vel[1]) == pytest.approx(-1.0, abs=0.35) and abs(float(root_vel[0])) < 0.3
    ref.steer(torch.tensor([1.0, 0.0]), run=True)
    assert torch.allclose(ref.desired_vel, torch.tensor([RUN_SPEED, 0.0], dtype=torch.float64))
    assert float(ref.desired_facing) == pytest.approx(0.0)
    ref.steer(torch.zeros(2))
    assert float(ref.desired_vel.norm()) == 0.0 and float(ref.desired_facing) == pytest.approx(0.0)


def test_the_steered_character_tracks_the_controller_and_restarts_in_its_pose(untrained_run):
    """The character starts in the controller's pose (root above the ghost's, by at most the lift that clears the
    floor); each step the shard tracks the controller's next frame and the ghost (in the world) is the controller's
    pose now; a fall puts the character back into the controller's pose of that moment, which has walked on."""
    live = SteeredCharacter(untrained_run, _matcher(), ghost="world")
    assert live.clips == ["motion matching (steered)"]

    def at_ghost() -> None:
        sim, ghost = live.bodies()[0][0], live.ghost()[0][0]
        assert np.allclose(sim[:2], ghost[:2], atol=1e-5) and 0.0 <= sim[2] - ghost[2] < 0.1

    at_ghost()
    start = live.ghost()[0][0].copy()
    live.steer(torch.tensor([0.0, -1.0]))
    for _ in range(30):
        assert live.step()
        assert torch.equal(live.shard.kin_next.pos, live.reference.next.kin.pos)
    assert np.linalg.norm(live.ghost()[0][0][:2] - start[:2]) > 0.2  # the controller walked on

    class Flail(torch.nn.Module):
        def forward(self, sim, kin_next):
            return torch.full((sim.pos.shape[0], untrained_run.character.num_joints, 3), 3.0)

    untrained_run.models.policy = Flail()
    for _ in range(600):
        if not live.step():
            break
    assert live.falls == 1 and live.alive_s == 0.0
    at_ghost()


def test_the_steered_ghost_is_drawn_on_the_character_on_flat_ground(untrained_run):
    """On flat ground the controller's pose is drawn on the character by default (as a clip's is): its root
    above the simulated root, at the controller's heights, turned about the vertical only; in the world, it is
    the controller's pose itself. The character has walked off the controller's line by then."""
    live = SteeredCharacter(untrained_run, _matcher())
    assert live.ghost_place == "character"
    live.steer(torch.tensor([0.0, -1.0]))
    for _ in range(30):
        assert live.step()
    live.shard.sim.pos[0, :, 0] += 0.5  # as if the character had drifted off the controller's line
    pos, rot = live.ghost()
    now = live.reference.now.kin
    sim = live.bodies()[0]
    assert np.allclose(pos[0, :2], sim[0, :2], atol=1e-6) and np.allclose(pos[:, 2], now.pos[0, :, 2], atol=1e-6)
    assert np.allclose(np.linalg.norm(pos - pos[:1], axis=-1), np.linalg.norm(now.pos[0] - now.pos[0, :1], axis=-1),
                       atol=1e-6)  # a rigid motion: the pose is the controller's
    live.ghost_place = "world"
    assert np.allclose(live.ghost()[0], now.pos[0].double().numpy())


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (apt-get install chromium)")
def test_a_key_press_on_the_page_turns_the_controllers_desired_direction(untrained_run):
    """`view --control`'s page in headless Chromium: pressing D (right, as the follow camera sees it) turns the
    controller's desired facing by -90 degrees from W's (forward), shift+W asks for the run speed, and the
    page's stop button zeroes the stick."""
    from supertrack.viz.view import Viewer

    live = SteeredCharacter(untrained_run, _matcher())
    viewer = Viewer(live, host="127.0.0.1", port=free_port())

    def pressed(key: str, move: str) -> None:
        page.keyboard.press(key)
        deadline = time.monotonic() + 20
        while viewer.last_move != move and time.monotonic() < deadline:
            time.sleep(0.05)
        assert viewer.last_move == move, f"{key} did not reach the controller"

    with viewer_page(viewer) as page:
        page.get_by_text("steer (keys W A S D").wait_for(timeout=60_000)  # the panel has arrived
        pressed("w", "forward")
        forward = live.desired_heading
        assert float(live.reference.desired_vel.norm()) == pytest.approx(WALK_SPEED)
        viewer.last_move = ""
        pressed("d", "right")
        fx, fy = viewer.last_view  # right of the camera's forward at that press: (fy, -fx)
        assert live.desired_heading == pytest.approx(math.degrees(math.atan2(-fx, fy)), abs=1e-6)
        turn = (live.desired_heading - forward + 180) % 360 - 180
        assert turn == pytest.approx(-90.0, abs=15.0)  # the follow camera turns a little between the presses
        viewer.last_move = ""
        pressed("Shift+W", "forward")
        assert float(live.reference.desired_vel.norm()) == pytest.approx(RUN_SPEED)
        page.get_by_role("button", name="stop").click()
        deadline = time.monotonic() + 20
        while viewer.last_move != "stop" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert float(live.reference.desired_vel.norm()) == 0.0


def _gap(ref: ControlledReference, pos: torch.Tensor, rot: torch.Tensor) -> tuple[float, float]:
    distance, angle = ref.gap(pos, rot)
    return distance, math.degrees(angle)


def test_follow_pulls_the_controller_part_of_the_way_by_a_rigid_motion():
    """A root 0.5 m off the controller's on the ground and turned 60 degrees from it: follow(.., 0.5) halves both
    gaps exactly; ``now`` and ``next`` keep every body's height, every distance between bodies, and their speeds
    (a rigid motion about the vertical), their velocities turned with them; and the controller walks on from there
    (its next frame about one frame's step from the moved one)."""
    from supertrack.control.matcher import yaw_quat
    from supertrack.math.quat import quat_mul, quat_rotate

    character = build_from_skeleton(clips()[0].skeleton, "synthetic", clips())
    ref = ControlledReference(_matcher(), character)
    ref.steer(torch.tensor([0.0, -1.0]))
    for _ in range(30):
        ref.advance()
    kin = ref.now.kin
    root_pos = kin.pos[0, 0].double() + torch.tensor([0.4, 0.3, 0.05], dtype=torch.float64)
    root_rot = quat_mul(yaw_quat(torch.tensor(math.radians(60.0), dtype=torch.float64)), kin.rot[0, 0].double())
    distance, angle = _gap(ref, root_pos, root_rot)
    assert distance == pytest.approx(0.5, abs=1e-9) and angle == pytest.approx(60.0, abs=1e-6)
    before = (ref.now, ref.next)
    ref.follow(root_pos, root_rot, 0.5)
    distance, angle = _gap(ref, root_pos, root_rot)
    assert distance == pytest.approx(0.25, abs=1e-6) and angle == pytest.approx(30.0, abs=1e-4)
    turn = yaw_quat(torch.tensor(math.radians(30.0), dtype=torch.float64))
    for old, new in zip(before, (ref.now, ref.next), strict=True):
        o, n = old.kin, new.kin
        assert torch.allclose(n.pos[..., 2], o.pos[..., 2], atol=1e-5)
        assert torch.allclose(torch.cdist(n.pos[0], n.pos[0]), torch.cdist(o.pos[0], o.pos[0]), atol=1e-5)
        for name in ("vel", "ang"):
            assert torch.allclose(getattr(n, name).double(), quat_rotate(turn.expand(o.rot.shape[1], 4),
                                                                         getattr(o, name)[0].double()), atol=1e-4)
        assert torch.allclose(new.joint_vel, old.joint_vel, atol=1e-4)
    moved = ref.next.kin.pos[0, 0].clone()
    ref.advance()
    assert float((ref.now.kin.pos[0, 0] - moved).norm()) < 1e-5  # now is the moved next
    assert float((ref.next.kin.pos[0, 0, :2] - moved[:2]).norm()) < 0.05  # then one frame's walk on from it
    with pytest.raises(SupertrackError, match=r"fraction 1.5 is not in \[0, 1\]"):
        ref.follow(root_pos, root_rot, 1.5)


def test_the_anchor_halves_the_gap_every_halflife():
    """The share of the gap closed each frame halves it in one half-life: (1 - f)^(fps x halflife) = 1/2; no
    half-life (None or 0) is no pull, and a negative one an error."""
    f = follow_fraction(1.0, 60.0)
    assert (1.0 - f) ** 60 == pytest.approx(0.5) and follow_fraction(0.25, 60.0) > f
    assert follow_fraction(None, 60.0) == 0.0 and follow_fraction(0.0, 60.0) == 0.0
    with pytest.raises(SupertrackError, match="anchor half-life -1 s"):
        follow_fraction(-1.0, 60.0)


def test_with_an_anchor_the_controller_stays_with_the_character(untrained_run):
    """An untrained character stumbles while the controller walks on at 1 m/s: in its first 2/3 s (before it
    falls) the controller gets 0.4 m and more ahead of it without an anchor, and stays less than half as far
    ahead, and turned less far from it (by 0.6 of the angle or less), pulled onto it with a 0.1 s half-life."""
    gaps = {}
    for halflife in (None, 0.1):
        live = SteeredCharacter(untrained_run, _matcher(), anchor_halflife=halflife)
        live.steer(torch.tensor([0.0, -1.0]))
        for _ in range(40):
            assert live.step()
        gaps[halflife] = live.gap()
    (free_m, free_rad), (anchored_m, anchored_rad) = gaps[None], gaps[0.1]
    assert free_m > 0.4 and anchored_m < 0.5 * free_m and abs(anchored_rad) < 0.6 * abs(free_rad)


def test_bench_steer_measures_each_arm_on_the_same_player(untrained_run):
    """bench steer's arms: no anchor first, then each half-life; each with its falls, its gaps (median <= p95 <=
    max) and the character's follow errors against the player; the anchored arm's gap is the smaller."""
    from supertrack.bench.steer import bench_steer, describe

    r = bench_steer(lambda h: SteeredCharacter(untrained_run, _matcher(), anchor_halflife=h), [0.1], seconds=4.0,
                    player_seed=1, settle_s=0.5)
    free, anchored = r["arms"]
    assert free["anchor_halflife_s"] is None and anchored["anchor_halflife_s"] == 0.1
    for arm in (free, anchored):
        g = arm["gap_m"]
        assert 0.0 <= g["median"] <= g["p95"] <= g["max"] and arm["frames"] == 240
        assert arm["velocity_error_m_s"]["mean"] >= 0.0 and 0.0 <= arm["facing_error_deg"]["mean"] <= 180.0
    assert anchored["gap_m"]["median"] < free["gap_m"]["median"]
    assert describe(free).startswith("no anchor: ") and describe(anchored).startswith("anchor 0.1 s: ")
    with pytest.raises(SupertrackError, match="must be above 0"):
        bench_steer(lambda h: None, [0.0])


def test_bench_steer_refuses_half_lives_that_are_not_numbers(capsys):
    from supertrack.cli import main

    assert main(["bench", "steer", "no_such_run", "--control", "x.bvh", "--anchor-halflife", "1,soon"]) == 2
    assert "--anchor-halflife '1,soon': seconds, comma-separated" in capsys.readouterr().err
