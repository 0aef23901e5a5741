"""Where the mocap ghost is drawn: on the character (moved on the ground onto the simulated root and its
heading) or in the world; each against a worked case."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from supertrack.errors import SupertrackError
from supertrack.math.quat import quat_from_axis_angle, quat_identity, quat_mul, quat_normalize
from supertrack.sim.step import GymConfig
from supertrack.sim.terrain import TerrainConfig
from supertrack.state import BodyState
from supertrack.viz.ghost import default_place, heading_between, on_character, placed
from supertrack.viz.live import LiveCharacter


def _about(axis: tuple[float, float, float], angle: float) -> torch.Tensor:
    return quat_from_axis_angle(torch.tensor(axis, dtype=torch.float64), torch.tensor(angle, dtype=torch.float64))


def _same_rotation(a: torch.Tensor, b: torch.Tensor) -> bool:
    return bool(((a * b).sum(-1).abs() > 1 - 1e-9).all())


def test_the_heading_between_two_rotations_is_the_turn_about_the_vertical():
    """A rotation turned about +z by 40 degrees has that turn as its heading from the first, whatever the first's
    tilt; a tilt alone has none; a half turn about a horizontal axis (no twist to speak of) gives the identity."""
    torch.manual_seed(0)
    tilted = quat_normalize(torch.randn(5, 4, dtype=torch.float64))
    turn = _about((0.0, 0.0, 1.0), math.radians(40.0)).expand(5, 4)
    assert _same_rotation(heading_between(tilted, quat_mul(turn, tilted)), turn)
    upright = quat_identity((1,), dtype=torch.float64)
    pitched = _about((0.0, 1.0, 0.0), 0.3)[None]
    assert _same_rotation(heading_between(upright, pitched), upright)
    assert _same_rotation(heading_between(upright, _about((1.0, 0.0, 0.0), math.pi)[None]), upright)


def test_the_ghost_on_the_character_is_moved_onto_its_root_and_heading():
    """Worked case: the mocap's root at (1, 0, 0.9) facing +x, a second body 0.5 m ahead of it moving at 1 m/s along
    +x; the simulated root at (3, 2, 0.85), turned 90 degrees to the left and pitched 0.3 rad. On the character the
    ghost's root is at (3, 2, 0.9) (its own height), the second body at (3, 2.5, 0.9) moving along +y, both turned
    90 degrees about +z."""
    z = torch.zeros(1, 2, 3, dtype=torch.float64)
    pos = torch.tensor([[[1.0, 0.0, 0.9], [1.5, 0.0, 0.9]]], dtype=torch.float64)
    vel = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]], dtype=torch.float64)
    ref = BodyState(pos, vel, quat_identity((1, 2), dtype=torch.float64), z)
    left = _about((0.0, 0.0, 1.0), math.pi / 2)
    sim_rot = quat_mul(left, _about((0.0, 1.0, 0.0), 0.3))[None]
    ghost = on_character(ref, torch.tensor([[3.0, 2.0, 0.85]], dtype=torch.float64), sim_rot)
    assert torch.allclose(ghost.pos, torch.tensor([[[3.0, 2.0, 0.9], [3.0, 2.5, 0.9]]], dtype=torch.float64))
    assert torch.allclose(ghost.vel[0, 1], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)
    assert _same_rotation(ghost.rot, left.expand(1, 2, 4))


def test_the_ghost_on_the_character_keeps_the_pose_and_heights():
    """A rigid move on the ground: every distance between bodies and every body's height stay the mocap's, the
    ghost's root is above the simulated root, and ``world`` leaves the mocap where it is. The default is the
    character unless the policy tracks the mocap's place (rough ground, or the drift on flat ground)."""
    torch.manual_seed(1)

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, dtype=torch.float64)

    ref = BodyState(rand(3, 6, 3), rand(3, 6, 3), quat_normalize(rand(3, 6, 4)), rand(3, 6, 3))
    sim = BodyState(rand(3, 6, 3), ref.vel, quat_normalize(rand(3, 6, 4)), ref.ang)
    ghost = placed(ref, sim, "character")
    assert torch.allclose(torch.cdist(ghost.pos, ghost.pos), torch.cdist(ref.pos, ref.pos))
    assert torch.allclose(ghost.pos[..., 2], ref.pos[..., 2])
    assert torch.allclose(ghost.pos[:, 0, :2], sim.pos[:, 0, :2])
    assert torch.allclose(ghost.vel.norm(dim=-1), ref.vel.norm(dim=-1))
    assert placed(ref, sim, "world") is ref
    with pytest.raises(SupertrackError, match="ghost place 'beside'"):
        placed(ref, sim, "beside")
    flat, rough = GymConfig(), GymConfig(terrain=TerrainConfig(kind="rough"))
    assert default_place(flat) == "character" and default_place(rough) == "world"
    assert default_place(GymConfig(drift_on_flat=True)) == "world"  # that policy tracks the mocap's place too


def test_the_live_characters_ghost_is_where_its_place_says(untrained_run):
    """The live character (``view``) draws the ghost on the character by default on flat ground: its root above the
    simulated root; at ``world``, the reference's own bodies."""
    live = LiveCharacter(untrained_run)
    assert live.ghost_place == "character"
    for _ in range(20):
        live.step()
    sim_pos, _ = live.bodies()
    ghost_pos, _ = live.ghost()
    assert np.allclose(ghost_pos[0, :2], sim_pos[0, :2], atol=1e-6)
    live.ghost_place = "world"
    kin = live.shard.kinematic(0).kin
    assert np.allclose(live.ghost()[0], kin.pos[0].double().numpy())
    with pytest.raises(SupertrackError, match="ghost place"):
        LiveCharacter(untrained_run, ghost="beside")
