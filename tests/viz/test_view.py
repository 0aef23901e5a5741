"""The live viewer: the character's shapes as drawn, the live character's clock and falls, and the page itself
in headless Chromium (Debian's package, which .ci/run installs): the character is drawn, and it moves."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from conftest import CHROMIUM, free_port, viewer_page

from supertrack.errors import SupertrackError
from supertrack.eval.run import Run
from supertrack.viz.live import LiveCharacter, character_shapes
from supertrack.viz.view import shape_mesh


@pytest.fixture
def run(untrained_run: Run) -> Run:
    return untrained_run


def test_shapes_are_the_models_geoms_on_their_bodies(run: Run):
    """One shape per geom of the character (not the floor), each on a body of the state, and meshes of a
    capsule's MuJoCo size: 2 x (half-length + radius) long along z, 2 x radius wide."""
    import mujoco

    shapes = character_shapes(run.character.mjcf)
    model = mujoco.MjModel.from_xml_string(run.character.mjcf)
    assert len(shapes) == int((model.geom_bodyid > 0).sum())
    assert {s.body for s in shapes} <= set(range(run.character.num_bodies))
    capsule = next(s for s in shapes if s.kind == "capsule")
    v, f = shape_mesh(capsule)
    r, half = capsule.size[0], capsule.size[1]
    extent = v.max(0) - v.min(0)
    assert extent[2] == pytest.approx(2 * (half + r), rel=1e-3) and extent[0] == pytest.approx(2 * r, rel=0.05)
    assert f.shape[1] == 3 and f.max() < len(v)


def test_the_live_character_counts_falls_and_restarts(run: Run):
    """Stepping advances the survival clock by 1/60 s a step; a policy that throws the joints about makes it fall
    (the evaluation's rule), which is counted and restarts the clock; restart() and a new clip start from the
    clip's first frame."""
    live = LiveCharacter(run)
    assert live.clips == run.reference.names and live.clips[1] == "second"
    for _ in range(6):
        assert live.step()
    assert live.alive_s == pytest.approx(6 / 60) and int(live.shard.t[0]) == 6
    pos, rot = live.bodies()
    assert pos.shape == (run.character.num_bodies, 3) and rot.shape == (run.character.num_bodies, 4)
    assert np.allclose(np.linalg.norm(rot, axis=1), 1.0, atol=1e-5)
    assert live.ghost()[0].shape == pos.shape
    live.restart(live.clips[1])
    assert live.clip == 1 and live.alive_s == 0.0 and int(live.shard.t[0]) == 0
    with pytest.raises(SupertrackError, match="unknown clip 'nope'"):
        live.restart("nope")

    class Flail(torch.nn.Module):
        def forward(self, sim, kin_next):
            return torch.full((sim.pos.shape[0], run.character.num_joints, 3), 3.0)

    run.models.policy = Flail()
    fell = [not live.step() for _ in range(600)]
    assert any(fell) and live.falls == sum(fell) and live.alive_s < 10.0


def _character_pixels(png: bytes) -> np.ndarray:
    """``[H, W]`` bool: the character's warm colour (its geoms' tan), not the white page, grey grid or blue ghost."""
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, b = img[..., 0], img[..., 2]
    return (r - b > 40) & (r > 80)


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (apt-get install chromium)")
def test_the_page_draws_the_character_and_it_moves(run: Run):
    """`view`'s page in headless Chromium: screenshots show the character (pixels of its colour), and they differ
    where it is (it moves: the policy is stepped live). The synthetic walk repeats every second,
    and a pose a whole cycle on can look the same, so screenshots every 0.3 s over 1.8 s are compared, each pair."""
    from supertrack.viz.view import Viewer

    viewer = Viewer(LiveCharacter(run), host="127.0.0.1", port=free_port())
    with viewer_page(viewer) as page:
        deadline = time.monotonic() + 60
        first = _character_pixels(page.screenshot())
        while first.sum() < 200 and time.monotonic() < deadline:  # the scene arrives over the websocket
            time.sleep(0.5)
            first = _character_pixels(page.screenshot())
        shots = [first]
        for _ in range(6):
            time.sleep(0.3)
            shots.append(_character_pixels(page.screenshot()))
    assert min(int(s.sum()) for s in shots) >= 200, "the character is not drawn"
    moved = max(int((a ^ b).sum()) for i, a in enumerate(shots) for b in shots[i + 1:])
    assert moved >= 50, f"the character did not move: {moved} pixels changed"
    assert viewer.steps > 30


@pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (apt-get install chromium)")
def test_the_pages_checkbox_moves_the_ghost_between_character_and_world(run: Run):
    """The panel's "the ghost on the character" checkbox, clicked in the page, sets where the live character draws
    the ghost: on flat ground it starts on the character, one click puts it where the mocap is, another back."""
    from supertrack.viz.view import Viewer

    live = LiveCharacter(run)
    assert live.ghost_place == "character"
    viewer = Viewer(live, host="127.0.0.1", port=free_port())
    with viewer_page(viewer) as page:
        box = page.get_by_label("the ghost on the character")
        box.wait_for(timeout=60_000)
        for want in ("world", "character"):
            box.click()
            deadline = time.monotonic() + 20
            while live.ghost_place != want and time.monotonic() < deadline:
                time.sleep(0.1)
            assert live.ghost_place == want


def test_the_world_model_predicts_open_loop_beside_the_simulation(run: Run):
    """With predict = 4, the world model steps beside the simulation with its PD targets and starts again from the
    simulated state every 4 frames: one frame after a new window begins it is one world-model step from the state
    the simulation had; without predict (or after a restart) there is no prediction, and a run with no world model
    cannot predict."""
    live = LiveCharacter(run)
    assert live.can_predict and live.predicted() is None
    live.predict = 4
    for _ in range(4):
        live.step()
    start = live.shard.sim
    targets = live.shard.control(run.models.policy)  # what step() will send next (control is deterministic)
    live.step()  # the fifth frame: a new window from `start`
    with torch.no_grad():
        expected = run.models.world_model.step(start, targets.rot, targets.vel, 1 / 60)
    pos, _ = live.predicted()
    assert np.allclose(pos, expected.pos[0].double().numpy(), atol=1e-5)
    assert not np.allclose(pos, live.bodies()[0], atol=1e-4)  # an untrained world model is not the simulation
    live.restart()
    assert live.predicted() is None
    run.models.world_model = None
    assert not LiveCharacter(run).can_predict


def test_the_drawn_ground_is_the_simulations_heightfield():
    """The terrain mesh's vertices are the field's samples, and its triangles are MuJoCo's: each triangle is
    planar and the ground's height (:func:`height_at`, checked against mj_ray in the terrain tests) at its
    centroid is the mean of its corners' (the other diagonal would miss by the cell's curvature)."""
    from supertrack.sim.terrain import TerrainConfig, height_at, make_heights
    from supertrack.viz.view import terrain_mesh

    cfg = TerrainConfig(kind="rough", amplitude=0.1, wavelength=0.4, size=3.0, cell=0.1, seed=4)
    vertices, faces = terrain_mesh(cfg)
    heights = make_heights(cfg)
    n = heights.shape[0]
    assert vertices.shape == (n * n, 3) and faces.shape == (2 * (n - 1) ** 2, 3) and faces.max() == n * n - 1
    assert np.allclose(vertices[:, 2], heights.ravel(), atol=1e-6)
    assert np.allclose(vertices[:, :2].min(0), -1.5) and np.allclose(vertices[:, :2].max(0), 1.5)
    corners = vertices[faces].astype(np.float64)  # [F, 3, 3]
    centroid = corners.mean(1)
    ground = height_at(torch.from_numpy(heights), cfg.cell, torch.from_numpy(centroid[:, :2])).numpy()
    assert np.allclose(ground, centroid[:, 2], atol=1e-6)
    up = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])[:, 2]
    assert (up > 0).all(), "every triangle faces up (counter-clockwise from above)"


def test_the_page_draws_rough_ground_and_throws_boxes(run: Run):
    """`view` on rough ground with boxes: the ground is the heightfield (copies around the origin), not the grid;
    with the clock off no box flies; "throw a box" throws one at the character as the gym would (2 m away, level
    with its chest, at 5 m/s), and the drawn box follows it; the clock on throws on its own."""
    from supertrack.sim.step import with_world
    from supertrack.viz.view import Viewer

    run.set_world(with_world(run.config.gym, terrain={"kind": "rough", "size": 4.0}, boxes={"mass": 5.0}))
    live = LiveCharacter(run)
    assert live.box_count == 2
    viewer = Viewer(live, host="127.0.0.1", port=free_port())
    try:
        assert type(viewer.floor).__name__ == "BatchedMeshHandle" and len(viewer.floor.batched_positions) == 9
        assert len(viewer.box_frames) == 2
        live.shard.boxes_on_clock = False
        for _ in range(70):  # past the first throw's time on the clock
            viewer.step()
        assert (live.boxes()[0][:, 2] < -5).all(), "a box flew with the clock off"
        chest = 0.5 * (live.shard.sim.pos[0, 0] + live.shard.sim.pos[0, run.character.head]).double().numpy()
        viewer.throw_box()
        viewer.step()
        pos, _ = live.boxes()
        away = np.linalg.norm(pos[0, :2] - chest[:2])
        assert 1.7 < away < 2.1 and abs(pos[0, 2] - chest[2]) < 0.1, (pos[0], chest)
        assert np.allclose(viewer.box_frames[0].position, pos[0]) and pos[1, 2] < -5
        live.shard.boxes_on_clock = True
        for _ in range(60):
            viewer.step()
        assert live.boxes()[0][1, 2] > -5, "the clock threw the next box"
    finally:
        viewer.stop()
