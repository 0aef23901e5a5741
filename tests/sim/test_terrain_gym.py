"""The gym on rough ground (paper §4.2): the reference walks on the terrain (every body raised by the ground's
height under the root), starts are lifted so that no geom begins inside a bump, the fall rule measures against
the ground below, and train / eval take the terrain from the command line."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN, synthetic_clip

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.cli import main
from supertrack.learn.config import load_yaml
from supertrack.sim.shard import GymShard
from supertrack.sim.step import GymConfig
from supertrack.sim.terrain import TerrainConfig, height_at, make_heights

BUMPY = TerrainConfig(kind="rough", amplitude=0.12, wavelength=0.4, size=6.0, cell=0.05, seed=2, tiles=3)


def _floor_contacts(shard: GymShard, i: int) -> list[float]:
    """Penetration depths (contact distances) between character ``i`` and the ground, as it stands now."""
    m = shard.models[i]
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, shard.state[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(m, d)
    floors = {g for g in range(m.ngeom) if m.geom_bodyid[g] == 0}
    return [float(c.dist) for c in d.contact[: d.ncon] if c.geom1 in floors or c.geom2 in floors]


def test_starts_on_rough_ground_do_not_begin_inside_it(character: Character, reference: Reference):
    """64 random starts on 12 cm bumps a wavelength of 40 cm: no geom is inside the ground (no contact deeper
    than a tenth of a millimetre); some starts rose by more than a centimetre above the ground under their root
    (the bumps matter: under a foot it can be higher), and the body states say where the MuJoCo state is."""
    shard = GymShard(character, reference, GymConfig(terrain=BUMPY, compile=False), 64, seed=1)
    depths = [min(_floor_contacts(shard, i), default=0.0) for i in range(64)]
    assert min(depths) > -1e-4, f"a start begins {-min(depths) * 100:.2f} cm inside the ground"
    placed = shard.maths.place(shard.clip, shard.t)  # raised onto the ground under the root only
    rose = shard.coordinates()[0][:, 2] - placed.qpos[:, 2]
    assert torch.allclose(shard.sim.pos[:, 0, 2].double(), shard.coordinates()[0][:, 2], atol=1e-5)
    assert float(rose.min()) >= 0.0 and float(rose.max()) > 0.01


def test_the_reference_walks_on_the_ground_and_falls_measure_against_it(character: Character,
                                                                         reference: Reference):
    """After steps on the terrain, K_next is the flat reference raised by the ground's height under its root,
    every body alike (rotations and velocities unchanged); plain PD on gentle bumps keeps its head within the
    fall rule of that reference for the first 48 frames, as on flat ground."""
    gentle = TerrainConfig(**{**BUMPY.__dict__, "amplitude": 0.03, "wavelength": 1.0})
    shard = GymShard(character, reference, GymConfig(terrain=gentle, compile=False, max_frames=0), 8, seed=0)
    heights = torch.tensor(make_heights(gentle))
    for _ in range(12):
        shard.step()
    flat = reference.lookup(shard.clip, shard.t + 1)
    rise = height_at(heights, gentle.cell, flat.kin.pos[:, 0, :2].double()).float()
    assert float(rise.abs().max()) > 0.002  # the ground under them is not at 0
    expected = flat.kin.pos.clone()
    expected[..., 2] += rise[:, None]
    assert torch.allclose(shard.kin_next.pos, expected, atol=1e-5)
    assert torch.equal(shard.kin_next.rot, flat.kin.rot) and torch.equal(shard.kin_next.vel, flat.kin.vel)
    assert not bool(shard.failed.any())


def test_flat_ground_is_the_gym_as_before(character: Character, reference: Reference):
    """With the default (flat) terrain the model has its plane and the reference is the clip's, unshifted."""
    shard = GymShard(character, reference, GymConfig(compile=False), 4, seed=0)
    assert shard.maths.ground is None and shard.model.nhfield == 0
    frame = reference.lookup(shard.clip, shard.t + 1)
    assert shard.maths.on_ground(frame) is frame


def test_train_and_eval_take_the_terrain_from_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """`train --terrain rough --terrain-amplitude 0.03` saves the terrain in config.yaml; `eval` on the run is on
    that ground and says so in its JSON (and its plot's name), `eval --terrain flat` is on flat ground,
    `--terrain-flat-share` leaves a share of it level, and a bad amplitude or share is one clear error."""
    from supertrack.mocap.bvh import write_bvh

    take = write_bvh(synthetic_clip(240), tmp_path / "walk.bvh")
    run = tmp_path / "run"
    tiny = [*TINY_TRAIN, "gym.terrain.size=8", "gym.terrain.tiles=3"]
    assert main(["train", "--data", str(take), "--iterations", "2", "--out", str(run), "--terrain", "rough",
                 "--terrain-amplitude", "0.03", *[a for s in tiny for a in ("--set", s)]]) == 0
    terrain = load_yaml(run / "config.yaml").gym.terrain
    assert (terrain.kind, terrain.amplitude, terrain.size, terrain.tiles) == ("rough", 0.03, 8.0, 3)
    assert terrain.flat_share == 0.0  # none of it level unless asked
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "2", "--max-seconds", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["terrain"]["kind"] == "rough" and res["terrain"]["amplitude"] == 0.03
    assert Path(res["survival_png"]).name == "survival_trained_rough3cm.png"
    assert main(["eval", str(run), "--terrain", "flat", "--episodes", "2", "--max-seconds", "1", "--json",
                 "--no-plots"]) == 0
    assert "terrain" not in json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert main(["eval", str(run), "--no-drift-end", "--episodes", "2", "--max-seconds", "1", "--json",
                 "--no-plots"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["drift_end"] is False
    assert main(["eval", str(run), "--terrain-flat-share", "0.5", "--episodes", "2", "--max-seconds", "1", "--json",
                 "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "0.5 of it level" in out and json.loads(out.strip().splitlines()[-1])["terrain"]["flat_share"] == 0.5
    assert main(["eval", str(run), "--terrain-amplitude", "-1", "--episodes", "2"]) == 2
    assert "amplitude" in capsys.readouterr().err
    assert main(["eval", str(run), "--terrain-flat-share", "1", "--episodes", "2"]) == 2
    assert "flat_share" in capsys.readouterr().err
    assert np.isfinite(res["normalized_episode_length"])
