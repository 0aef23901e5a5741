"""Thrown boxes: the model gets free boxes after the character, parked; a throw reaches its target when it
should, in MuJoCo's own integration; the directions are seeded."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from supertrack.sim.boxes import BoxConfig, throw, throw_angles, with_boxes


def test_the_model_gets_parked_boxes_after_the_character(character):
    """Two 5 kg cubes of 0.2 m: free bodies after the character's (its qpos first and unchanged), each of the mass
    asked, touching the character's geoms but not the ground, parked below it."""
    cfg = BoxConfig(mass=5.0)
    flat = mujoco.MjModel.from_xml_string(character.mjcf)
    m = mujoco.MjModel.from_xml_string(with_boxes(character.mjcf, cfg))
    assert m.nbody == flat.nbody + 2 and m.nq == flat.nq + 14 and m.nv == flat.nv + 12
    box = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "box0")
    assert box == flat.nbody and m.body_mass[box] == pytest.approx(5.0)
    assert np.allclose(m.qpos0[: flat.nq], flat.qpos0) and m.qpos0[flat.nq + 2] == -10.0
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "box0")
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    body_geom = int(np.nonzero(m.geom_bodyid == 1)[0][0])

    def collide(a: int, b: int) -> bool:
        return bool((m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a]))

    assert collide(g, body_geom) and not collide(g, floor)
    with pytest.raises(ValueError, match="boxes"):
        with_boxes(character.mjcf, BoxConfig(size=0.0))


def test_a_throw_reaches_its_target_after_distance_over_speed():
    """A box thrown at a point 1.3 m up from 2 m away at 5 m/s, in MuJoCo (240 Hz, gravity), is there 0.4 s later
    to within 2 cm, having flown level with it on average and no lower than it."""
    cfg = BoxConfig(mass=2.0)
    m = mujoco.MjModel.from_xml_string(
        f'<mujoco><option timestep="{1 / 240}"/><worldbody><body name="b"><freejoint/>'
        f'<geom type="box" size="0.1 0.1 0.1" mass="2"/></body></worldbody></mujoco>')
    d = mujoco.MjData(m)
    target = torch.tensor([0.5, -1.0, 1.3], dtype=torch.float64)
    start, vel = throw(target, torch.tensor(0.3 * math.pi, dtype=torch.float64), cfg)
    assert float((start - target)[:2].norm()) == pytest.approx(2.0) and float(start[2]) == pytest.approx(1.3)
    d.qpos[:3], d.qvel[:3] = start.numpy(), vel.numpy()
    heights = []
    for _ in range(int(round(cfg.flight_s * 240))):
        mujoco.mj_step(m, d)
        heights.append(d.qpos[2])
    assert np.linalg.norm(d.qpos[:3] - target.numpy()) < 0.02
    assert min(heights) > 1.29 and float(vel[:2].norm()) == pytest.approx(5.0)


def test_throw_directions_are_seeded_and_all_round():
    seeded = lambda seed: torch.Generator().manual_seed(seed)
    a = throw_angles(400, seeded(2))
    assert torch.equal(a, throw_angles(400, seeded(2))) and not torch.equal(a, throw_angles(400, seeded(3)))
    assert float(a.min()) < -2.8 and float(a.max()) > 2.8
