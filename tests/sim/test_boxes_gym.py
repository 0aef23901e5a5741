"""Boxes thrown in the gym (paper §5.1.7): with none the shard is as before; with boxes the character's frames are
the same as without them until the first box lands, each throw starts where it should, the boxes hit, and eval,
render and bench boxes take them from the command line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mujoco
import numpy as np
import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.cli import main
from supertrack.sim.boxes import BoxConfig
from supertrack.sim.shard import GymShard
from supertrack.sim.step import GymConfig
from supertrack.viz.render import viz_mjcf

HEAVY = BoxConfig(mass=20.0)


def _gym(boxes: BoxConfig) -> GymConfig:
    return GymConfig(compile=False, max_frames=0, boxes=boxes)


def test_no_boxes_no_change_to_the_model(character: Character, reference: Reference):
    shard = GymShard(character, reference, _gym(BoxConfig()), 2, seed=0)
    assert shard.model.nq == mujoco.MjModel.from_xml_string(character.mjcf).nq and shard.qpos(0).shape == (
        shard.layout.nq,)


def test_the_character_moves_as_without_boxes_until_the_first_box_lands(character: Character, reference: Reference):
    """Same seed, 20 kg boxes or none: the same starts and, until the first throw reaches the characters (1 s, then
    0.4 s of flight), the same body states (the boxes' coordinates after the character's; the PD targets and the
    target-velocity forces on the character's dofs only)."""
    plain = GymShard(character, reference, _gym(BoxConfig()), 6, seed=3)
    boxed = GymShard(character, reference, _gym(HEAVY), 6, seed=3)
    assert boxed.model.nq == plain.model.nq + 14
    fps = int(reference.fps)
    for f in range(fps + 12):  # the first throw at step 60 is still 0.2 s from the characters
        a, b = plain.step(), boxed.step()
        assert len(a) == len(b)
        assert torch.allclose(plain.sim.pos, boxed.sim.pos, atol=1e-5), f"step {f}"
        assert torch.allclose(plain.sim.vel, boxed.sim.vel, atol=1e-4), f"step {f}"
    assert np.allclose(plain.state[:, 1 : 1 + plain.layout.nq], boxed.state[:, 1 : 1 + plain.layout.nq], atol=1e-6)


def test_a_throw_starts_two_metres_away_level_with_the_chest_and_hits(character: Character, reference: Reference):
    """A box every 0.1 s (8 in each model, so none is thrown again within 0.8 s): at the first throw, 0.1 s in
    while the characters still stand, box0 of each is 2 m (horizontally) from where its chest will be 0.4 s on,
    level with it, flying at 5 m/s towards it; 0.5 s later most of those boxes have hit (slowed well below their
    5 m/s) and the characters have been knocked off the course they had without boxes."""
    volley = dataclasses.replace(HEAVY, every_s=0.1, count=8)
    plain = GymShard(character, reference, _gym(BoxConfig()), 8, seed=5)
    boxed = GymShard(character, reference, _gym(volley), 8, seed=5)
    for _ in range(5):
        plain.step()
        boxed.step()
    sim = boxed.sim
    aim = 0.5 * (sim.pos[:, 0] + sim.pos[:, character.head]).double() + volley.flight_s * sim.vel[:, 0].double()
    boxed.step()  # the throw, then its first control step of flight
    plain.step()
    q = 1 + boxed.layout.nq  # box0's position in a state row
    v = 1 + boxed.model.nq + boxed.layout.nv  # and its velocity
    start = torch.from_numpy(boxed.state[:, q : q + 3]) - torch.from_numpy(boxed.state[:, v : v + 3]) / reference.fps
    away = (start - aim)[:, :2].norm(dim=-1)
    assert torch.allclose(away, torch.full((8,), 2.0, dtype=torch.float64), atol=0.02)
    assert torch.allclose(start[:, 2], aim[:, 2], atol=0.02)
    speed = torch.from_numpy(boxed.state[:, v : v + 2]).norm(dim=-1)
    assert torch.allclose(speed, torch.full((8,), 5.0, dtype=torch.float64), atol=0.01)
    for _ in range(int(reference.fps) // 2 - 1):
        plain.step()
        boxed.step()
    speed = torch.from_numpy(boxed.state[:, v : v + 2]).norm(dim=-1)
    assert int((speed < 3.0).sum()) >= 6, f"box0 speeds 0.5 s after the throw: {speed.tolist()}"
    knocked = (boxed.sim.pos[:, 0] - plain.sim.pos[:, 0]).norm(dim=-1)
    assert int((knocked > 0.05).sum()) >= 6, knocked.tolist()


def test_the_video_model_draws_the_boxes_and_only_the_characters_puppets(character: Character):
    m = mujoco.MjModel.from_xml_string(viz_mjcf(character, [(0.3, 0.6, 1.0, 0.3)], boxes=HEAVY))
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(m.nbody)]
    assert names[character.num_bodies + 1 : character.num_bodies + 3] == ["box0", "box1"]
    assert sum(n.startswith("puppet0_") for n in names) == character.num_bodies
    plain = mujoco.MjModel.from_xml_string(viz_mjcf(character, [(0.3, 0.6, 1.0, 0.3)]))
    assert m.nq == plain.nq + 14


def test_eval_and_bench_boxes_from_the_command_line(tmp_path: Path, capsys):
    """eval --boxes records the boxes and names its plot after them; bench boxes writes one line a run with a
    figure per mass, and refuses masses out of order; a negative mass is one clear error."""
    from conftest import TINY_TRAIN, synthetic_clip

    from supertrack.mocap.bvh import write_bvh

    take = write_bvh(synthetic_clip(240), tmp_path / "walk.bvh")
    run = tmp_path / "run"
    tiny = TINY_TRAIN
    assert main(["train", "--data", str(take), "--iterations", "2", "--out", str(run),
                 *[a for s in tiny for a in ("--set", s)]]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "3", "--max-seconds", "1.5", "--boxes", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["boxes"]["mass"] == 5.0 and out["boxes"]["speed"] == 5.0
    assert Path(out["survival_png"]).name == "survival_trained_boxes5kg.png"
    assert main(["bench", "boxes", str(run), "--masses", "0,20", "--episodes", "3", "--max-seconds", "1.5",
                 "--out", str(tmp_path / "b"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = res["runs"][0]["masses"]
    assert [r["mass_kg"] for r in rows] == [0.0, 20.0] and (tmp_path / "b" / "boxes.png").exists()
    assert json.loads((tmp_path / "b" / "boxes.json").read_text())["runs"][0]["run"] == str(run)
    assert main(["bench", "boxes", str(run), "--masses", "5,1"]) == 2
    assert "lightest first" in capsys.readouterr().err
    assert main(["eval", str(run), "--boxes", "-1", "--episodes", "2"]) == 2
    assert "boxes" in capsys.readouterr().err
