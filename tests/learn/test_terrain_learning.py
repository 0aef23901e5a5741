"""What the networks see and learn on rough ground (paper §4.2): each body's height above the ground under it
(against MuJoCo's ray cast), the drift of the simulated root from the reference's (a worked case), the drift
loss terms and terminations, and a short training run on rough ground whose losses fall and whose policy is then
run on the ground it is evaluated on."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from test_trainer import close, fill, make_trainer, tiny_config, train

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.learn.features import DRIFT_FEATURES, DRIFT_SCALE, Normalizer, local, root_drift
from supertrack.learn.losses import tracking_terms
from supertrack.learn.networks import NetConfig, Policy
from supertrack.math.quat import quat_from_axis_angle
from supertrack.sim.step import (
    END_CAUSES,
    GymConfig,
    drift_hits,
    failure_cause,
    has_failed,
    policy_ground,
    sees_drift,
    with_world,
)
from supertrack.sim.terrain import Ground, TerrainConfig, make_heights, with_terrain
from supertrack.state import BodyState

ROUGH = TerrainConfig(kind="rough", amplitude=0.1, wavelength=0.5, size=4.0, cell=0.05, seed=3, tiles=3)


def _state(pos: list[list[float]], yaw: float = 0.0) -> BodyState:
    p = torch.tensor(pos, dtype=torch.float32)
    rot = quat_from_axis_angle(torch.tensor([0.0, 0.0, 1.0]), torch.tensor(yaw)).expand(p.shape[0], 4).clone()
    return BodyState(p, torch.zeros_like(p), rot, torch.zeros_like(p))


def test_heights_above_the_ground_are_mujocos_ray_distances(character: Character):
    """Local(X)'s heights on rough ground are each body's distance down to the terrain (mj_ray on the model the gym
    steps), at 50 random points across the tiles; on flat ground they are world z."""
    m = mujoco.MjModel.from_xml_string(with_terrain(character.mjcf, ROUGH))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-5.5, 5.5, size=(50, 2))
    z = rng.uniform(0.2, 1.5, size=50)
    x = _state([[a, b, c] for (a, b), c in zip(xy, z, strict=True)])
    heights = local(x, Ground.of(ROUGH)).height
    hit = np.zeros(1, np.int32)
    for k in range(50):
        dist = mujoco.mj_ray(m, d, np.array([xy[k, 0], xy[k, 1], z[k]]), np.array([0.0, 0.0, -1.0]), None, 1, -1,
                             hit)
        assert hit[0] >= 0 and float(heights[k]) == pytest.approx(dist, abs=1e-5)
    assert torch.equal(local(x).height, x.pos[:, 2]) and torch.equal(local(x, Ground.level()).height, x.pos[:, 2])


def test_root_drift_of_a_worked_case():
    """The simulated root yawed 90 degrees at the origin, the reference's 0.5 m along world x and yawed 180: in the
    simulated root's frame the reference is 0.5 m to its right (-y) and turned a further 90 degrees; the two-axis
    difference is that of a 90-degree yaw. Identical roots give zeros."""
    sim = _state([[0.0, 0.0, 0.9]], yaw=math.pi / 2)
    kin = _state([[0.5, 0.0, 0.9]], yaw=math.pi)
    d = root_drift(sim.map(lambda t: t[None]), kin.map(lambda t: t[None]))[0] * DRIFT_SCALE
    assert torch.allclose(d[:3], torch.tensor([0.0, -0.5, 0.0]), atol=1e-6)
    # two-axis of a yaw of 90 degrees: its x column (0, 1, 0) and y column (-1, 0, 0), less the identity's
    assert torch.allclose(d[3:], torch.tensor([0.0, 1.0, 0.0, -1.0, 0.0, 0.0]) - torch.tensor([1.0, 0, 0, 0, 1, 0]),
                          atol=1e-6)
    assert torch.allclose(root_drift(sim.map(lambda t: t[None]), sim.map(lambda t: t[None])), torch.zeros(1, 9),
                          atol=1e-6)


def test_drift_terms_and_terminations_on_rough_ground_or_with_the_drift_on_flat_ground():
    """tracking_terms on rough ground adds rpos (L1 of the roots' world offset, per component) and rrot; a root 1.2 m
    off or turned 100 degrees ends the episode on rough ground once it is 48 frames long, 0.8 m and 80 degrees do
    not, and so on flat ground with gym.drift_on_flat; on flat ground without it none does."""
    kin = _state([[0.0, 0.0, 0.9], [0.0, 0.0, 1.6]])
    sim = _state([[0.3, 0.0, 0.9], [0.3, 0.0, 1.6]])
    terms = tracking_terms(sim.map(lambda t: t[None]), kin.map(lambda t: t[None]), Ground.level(), drift=True)
    assert float(terms["rpos"]) == pytest.approx(0.1) and float(terms["rrot"]) == pytest.approx(0.0, abs=1e-6)
    assert "rpos" not in tracking_terms(sim, kin) and "rpos" not in tracking_terms(sim, kin, Ground.of(ROUGH))
    rough, flat = GymConfig(terrain=ROUGH), GymConfig()
    k = BodyState.stack([kin] * 4, dim=0)
    s = BodyState.stack([_state([[1.2, 0, 0.9], [1.2, 0, 1.6]]), _state([[0.8, 0, 0.9], [0.8, 0, 1.6]]),
                         _state([[0, 0, 0.9], [0, 0, 1.6]], yaw=math.radians(100)),
                         _state([[0, 0, 0.9], [0, 0, 1.6]], yaw=math.radians(80))], dim=0)
    old = torch.full((4,), 48)
    strayed, turned = drift_hits(s, k, old, rough)
    assert strayed.tolist() == [True, False, False, False] and turned.tolist() == [False, False, True, False]
    assert not torch.cat(drift_hits(s, k, torch.full((4,), 47), rough)).any()
    assert not torch.cat(drift_hits(s, k, old, flat)).any()
    assert has_failed(s, k, 1, old, rough).tolist() == [True, False, True, False]
    assert not has_failed(s, k, 1, old, flat).any()
    assert has_failed(s, k, 1, old, GymConfig(drift_on_flat=True)).tolist() == [True, False, True, False]
    # the cause (1 + its index in END_CAUSES): strayed for the root 1.2 m off, turned for the one turned 100
    # degrees; then the first, also 0.5 m lower (its head off the reference's by more than 0.25 m), fell; a
    # non-finite one diverged; the last, moved 1.2 m and turned 100 degrees, strayed (the first cause that holds)
    code = {why: 1 + i for i, why in enumerate(END_CAUSES)}
    assert failure_cause(s, k, 1, old, rough).tolist() == [code["strayed"], 0, code["turned"], 0]
    s.pos[0, :, 2] -= 0.5
    s.pos[1, 0, 0] = float("nan")
    s.pos[3, :, 0] += 1.2
    s.rot[3] = s.rot[2]
    assert failure_cause(s, k, 1, old, rough).tolist() == [code["fell"], code["diverged"], code["turned"],
                                                            code["strayed"]]


def test_the_policys_ground_is_the_terrains_flat_grounds_with_the_drift_or_none():
    """policy_ground: rough ground's heights; with gym.drift_on_flat, flat ground's (height 0 everywhere, so heights
    stay world z); on flat ground without it none (no drift inputs)."""
    assert policy_ground(GymConfig()) is None
    level = policy_ground(GymConfig(drift_on_flat=True))
    assert level is not None and float(level(torch.tensor([[3.0, -7.0], [0.1, 0.2]])).abs().max()) == 0.0
    rough = policy_ground(GymConfig(terrain=ROUGH, drift_on_flat=True))
    assert torch.equal(rough.heights, torch.tensor(make_heights(ROUGH)).float())


def test_without_the_drift_on_rough_ground_the_policy_sees_the_heights_alone_and_only_falls_end(character: Character):
    """gym.drift_on_rough=false: the policy keeps rough ground's heights but takes no drift inputs (its first layer
    is 9 narrower than with them, and moving the reference's root by one period of the terrain, 4 m, and turning it
    100 degrees changes nothing it sees), and a root 1.2 m off or turned 100 degrees ends no episode."""
    cfg = GymConfig(terrain=ROUGH, drift_on_rough=False)
    ground = policy_ground(cfg)
    assert not sees_drift(cfg) and sees_drift(GymConfig(terrain=ROUGH)) and ground is not None
    assert torch.equal(ground.heights, torch.tensor(make_heights(ROUGH)).float())
    b, j = character.num_bodies, character.num_joints
    nets = {drift: Policy(b, j, NetConfig(1, 8), Normalizer.empty(16 * b + 3), character.hinge_axes[1:],
                          character.hinge_mask, ground=ground, drift=drift) for drift in (False, True)}
    assert nets[True].net[0].in_features - nets[False].net[0].in_features == DRIFT_FEATURES

    def one(x: BodyState) -> BodyState:
        return x.map(lambda t: t[None])

    sim = _state([[0.0, 0.0, 0.9]] * b)
    kin, moved = _state([[0.0, 0.0, 0.9]] * b), _state([[ROUGH.size, 0.0, 0.9]] * b, yaw=math.radians(100))
    assert torch.equal(nets[False].features(one(sim), one(kin)), nets[False].features(one(sim), one(moved)))
    assert not torch.equal(nets[True].features(one(sim), one(kin)), nets[True].features(one(sim), one(moved)))
    s, k = BodyState.stack([_state([[1.2, 0, 0.9], [1.2, 0, 1.6]])], dim=0), BodyState.stack(
        [_state([[0, 0, 0.9], [0, 0, 1.6]], yaw=math.radians(100))], dim=0)
    old = torch.full((1,), 48)
    assert not torch.cat(drift_hits(s, k, old, cfg)).any() and not has_failed(s, k, 1, old, cfg)
    assert has_failed(s, k, 1, old, GymConfig(terrain=ROUGH))  # the same roots end the paper's episodes


def _train_with_drift_terms(tr, iterations: int) -> list[dict[str, float]]:
    """Fill the buffer and train ``iterations`` steps; the drift terms must be calibrated, and logged finite and
    above 0 at every step. The logged terms of each step."""
    try:
        fill(tr)
        rows = train(tr, iterations)
    finally:
        close(tr)
    assert {"rpos", "rrot"} <= set(tr.pol_weights.weights)
    assert all(math.isfinite(r[key]) and r[key] > 0 for r in rows for key in ("policy/rpos", "policy/rrot"))
    return rows


def test_a_short_run_on_rough_ground_learns_and_sees_the_ground_it_runs_on(character: Character,
                                                                         reference: Reference, tmp_path: Path):
    """The cpu preset shrunk, on 6 cm bumps: both networks hold the ground, the policy takes the 9 drift inputs more,
    the drift terms are calibrated and finite, and over 200 iterations the world model's position loss and the
    policy's local position loss fall; saved with the networks, the ground is replaced by flat ground's (height 0)
    when the run is put on flat ground. (The root drift term does not fall reliably this early: last 20 against
    first 20 iterations 0.90-1.09 over seeds 0-2 with MuJoCo 4.2, 0.91-1.05 after 400 iterations.)"""
    from supertrack.eval.run import Run

    cfg = tiny_config()
    cfg.gym.terrain = TerrainConfig(**{**ROUGH.__dict__, "amplitude": 0.06, "wavelength": 1.0})
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    pol, wm = tr.models.policy, tr.models.world_model
    heights = torch.tensor(make_heights(cfg.gym.terrain)).float()
    assert pol.ground is not None and torch.equal(pol.ground.heights, heights)
    assert pol.net[0].in_features == 2 * (16 * character.num_bodies + 3) + 9 and wm.ground is not None
    rows = _train_with_drift_terms(tr, 200)
    for key in ("world_model/pos", "policy/lpos"):
        values = [r[key] for r in rows]
        first, last = statistics.mean(values[:20]), statistics.mean(values[-20:])
        assert last < 0.95 * first, (key, first, last)
    assert torch.equal(pol.state_dict()["ground.heights"], pol.ground.heights)  # saved with the networks
    run = Run(tmp_path, cfg, character, reference, tr.models, tr.iteration, 0)
    run.set_world(with_world(cfg.gym, terrain={"kind": "flat"}))
    assert run.config.gym.terrain.kind == "flat" and run.config.gym.terrain.seed == cfg.gym.terrain.seed
    assert float(run.models.policy.ground.heights.abs().max()) == 0.0
    assert float(run.models.world_model.ground.heights.abs().max()) == 0.0


def test_a_short_run_with_the_drift_on_flat_ground_learns_the_drift_terms(character: Character, reference: Reference,
                                                                          tmp_path: Path):
    """gym.drift_on_flat: the policy takes the 9 drift inputs more and holds flat ground's heights (0), the world
    model sees no ground (its heights are world z either way), and 30 iterations calibrate and log finite rpos and
    rrot terms. (Whether the drift then falls is a learning result: a command's, not a test's.)"""
    cfg = tiny_config()
    cfg.gym.drift_on_flat = True
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    pol = tr.models.policy
    assert pol.net[0].in_features == 2 * (16 * character.num_bodies + 3) + 9 and tr.models.world_model.ground is None
    assert float(pol.ground.heights.abs().max()) == 0.0
    _train_with_drift_terms(tr, 30)
