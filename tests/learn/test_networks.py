"""Tests of the networks: the integrator of eq. (8)-(12), world-model outputs in world space, hinge masking, MLPs."""

from __future__ import annotations

import math

import torch
from torch import nn

from supertrack.learn.features import FeatureStats, Normalizer
from supertrack.learn.networks import NetConfig, Policy, WorldModel, integrate, integrate_velocities, mlp
from supertrack.math.quat import quat_identity, quat_rotate
from supertrack.math.targets import ALPHA, pd_targets
from supertrack.state import BodyState

C45 = math.cos(math.pi / 4)
YAW90 = torch.tensor([C45, 0.0, 0.0, C45])  # 90 degrees about +z


def state(n: int, b: int, root_rot: torch.Tensor | None = None) -> BodyState:
    """``n`` characters of ``b`` bodies at rest, identity rotations except the root's."""
    rot = quat_identity((n, b))
    if root_rot is not None:
        rot[:, 0] = root_rot
    return BodyState(torch.rand(n, b, 3), torch.zeros(n, b, 3), rot, torch.zeros(n, b, 3))


def fixed_output(net: nn.Sequential, bias: torch.Tensor) -> None:
    """Make an MLP output ``bias`` whatever its input (zero last-layer weights)."""
    with torch.no_grad():
        net[-1].weight.zero_()
        net[-1].bias.copy_(bias)


def test_integrate_worked_case():
    """v' = v + dt a, x' = x + dt v', w' = w + dt alpha, q' = exp(dt/2 w') q: w' = (0, 0, pi) over dt = 0.5
    turns the body by pi/2 about z."""
    dt = 0.5
    x = BodyState(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]), quat_identity((1,)),
                  torch.tensor([[0.0, 0.0, 0.0]]))
    acc = torch.tensor([[0.0, 0.0, 2.0]])
    ang_acc = torch.tensor([[0.0, 0.0, 2.0 * math.pi]])
    y = integrate(x, acc, ang_acc, dt)
    assert torch.allclose(y.vel, torch.tensor([[0.0, 1.0, 1.0]]))
    assert torch.allclose(y.pos, torch.tensor([[1.0, 0.5, 0.5]]))  # uses the new velocity (semi-implicit)
    assert torch.allclose(y.ang, torch.tensor([[0.0, 0.0, math.pi]]))
    assert torch.allclose(y.rot, YAW90[None], atol=1e-6)
    assert torch.allclose(quat_rotate(y.rot, torch.tensor([[1.0, 0.0, 0.0]])), torch.tensor([[0.0, 1.0, 0.0]]),
                          atol=1e-6)


def test_integrate_composes_world_frame_rotation_on_the_left():
    """The angular step is applied in the world frame: exp(dt/2 w') (x) q, not q (x) exp(dt/2 w')."""
    q = torch.tensor([[C45, C45, 0.0, 0.0]])  # 90 degrees about x
    x = BodyState(torch.zeros(1, 3), torch.zeros(1, 3), q, torch.zeros(1, 3))
    y = integrate(x, torch.zeros(1, 3), torch.tensor([[0.0, 0.0, math.pi]]), 0.5)
    # World yaw by 90 after a roll by 90: the body's local y (world z after the roll) stays world z.
    assert torch.allclose(quat_rotate(y.rot, torch.tensor([[0.0, 1.0, 0.0]])), torch.tensor([[0.0, 0.0, 1.0]]),
                          atol=1e-6)
    assert torch.allclose(y.rot.norm(dim=-1), torch.ones(1))


def test_mlp_layers_and_units():
    """mlp(i, o, NetConfig(L, U)) is L hidden Linear+ELU layers of U units and a linear output layer."""
    net = mlp(10, 7, NetConfig(3, 64))
    linears = [m for m in net if isinstance(m, nn.Linear)]
    assert len(linears) == 4 and sum(isinstance(m, nn.ELU) for m in net) == 3
    assert [(m.in_features, m.out_features) for m in linears] == [(10, 64), (64, 64), (64, 64), (64, 7)]
    assert isinstance(net[-1], nn.Linear)
    assert net(torch.zeros(5, 10)).shape == (5, 7)


def test_world_model_outputs_root_frame_accelerations_rotated_to_world():
    """A world model whose net outputs a fixed normalised value c gives c std + mean in the root frame, rotated by
    the root's rotation into world space, with shapes [N, B, 3]."""
    b, j, n = 2, 1, 4
    mean = torch.arange(6 * b, dtype=torch.float32) * 0.1
    std = torch.full((6 * b,), 2.0)
    stats = FeatureStats(Normalizer.empty(16 * b + 3), Normalizer.empty(9 * j), Normalizer(mean, std),
                         Normalizer.empty(6 * b))
    wm = WorldModel(b, j, NetConfig(2, 32), stats)
    fixed_output(wm.net, torch.ones(6 * b))
    x = state(n, b, YAW90)
    acc, ang = wm(x, quat_identity((n, j)), torch.zeros(n, j, 3))
    assert acc.shape == (n, b, 3) and ang.shape == (n, b, 3)
    local = (1.0 * std + mean).reshape(2, b, 3)  # [linear/angular, B, 3]

    def yaw90(v: torch.Tensor) -> torch.Tensor:  # (x, y, z) -> (-y, x, z)
        return torch.stack((-v[..., 1], v[..., 0], v[..., 2]), dim=-1)

    assert torch.allclose(acc, yaw90(local[0]).expand(n, b, 3), atol=1e-5)
    assert torch.allclose(ang, yaw90(local[1]).expand(n, b, 3), atol=1e-5)
    # More leading dimensions work too, and step() integrates those accelerations.
    x2 = x.map(lambda t: t[None].expand(3, *t.shape))
    acc2, _ = wm(x2, quat_identity((3, n, j)), torch.zeros(3, n, j, 3))
    assert acc2.shape == (3, n, b, 3)
    y = wm.step(x, quat_identity((n, j)), torch.zeros(n, j, 3), 0.1)
    assert torch.allclose(y.vel, 0.1 * acc, atol=1e-6)


def test_integrate_velocities_worked_case_and_equivalence():
    """v' given, x' = x + dt v', q' = exp(dt/2 w') q (w' = (0, 0, pi), dt = 0.5: a quarter turn about z); the
    same as integrate with a = (v' - v) / dt."""
    dt = 0.5
    x = BodyState(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]]), quat_identity((1,)),
                  torch.tensor([[0.0, 0.0, 0.3]]))
    vel, ang = torch.tensor([[0.0, 1.0, 1.0]]), torch.tensor([[0.0, 0.0, math.pi]])
    y = integrate_velocities(x, vel, ang, dt)
    assert torch.equal(y.vel, vel) and torch.equal(y.ang, ang)
    assert torch.allclose(y.pos, torch.tensor([[1.0, 0.5, 0.5]]))
    assert torch.allclose(y.rot, YAW90[None], atol=1e-6)
    z = integrate(x, (vel - x.vel) / dt, (ang - x.ang) / dt, dt)
    for name in ("pos", "vel", "rot", "ang"):
        assert torch.allclose(getattr(y, name), getattr(z, name), atol=1e-6), name


def test_velocity_world_model_outputs_next_velocities():
    """world_model.predicts=velocity: the net's fixed output c gives next velocities c std + mean (its own
    normaliser, from the kinematic next-frame velocities) in the root frame, rotated to world space, and
    step() moves the bodies with them; an unknown kind is refused."""
    b, j, n = 2, 1, 4
    mean = torch.arange(6 * b, dtype=torch.float32) * 0.1
    std = torch.full((6 * b,), 2.0)
    stats = FeatureStats(Normalizer.empty(16 * b + 3), Normalizer.empty(9 * j), Normalizer.empty(6 * b),
                         Normalizer(mean, std))
    wm = WorldModel(b, j, NetConfig(2, 32), stats, predicts="velocity")
    assert "vel_norm.mean" in wm.state_dict() and "accel_norm.mean" not in wm.state_dict()
    fixed_output(wm.net, torch.ones(6 * b))
    x = state(n, b, YAW90)
    local = (1.0 * std + mean).reshape(2, b, 3)
    world = torch.stack((-local[..., 1], local[..., 0], local[..., 2]), dim=-1)  # yaw 90: (x, y, z) -> (-y, x, z)
    y = wm.step(x, quat_identity((n, j)), torch.zeros(n, j, 3), 0.1)
    assert torch.allclose(y.vel, world[0].expand(n, b, 3), atol=1e-5)
    assert torch.allclose(y.ang, world[1].expand(n, b, 3), atol=1e-5)
    assert torch.allclose(y.pos, x.pos + 0.1 * y.vel, atol=1e-6)
    try:
        WorldModel(b, j, NetConfig(2, 32), stats, predicts="position")
    except ValueError as e:
        assert "one of ['acceleration', 'velocity']" in str(e)
    else:
        raise AssertionError("predicts='position' was accepted")


def test_policy_masks_hinge_offsets_onto_their_axis():
    """A hinge joint's offset is projected onto its axis; a ball joint's offset is left as it is."""
    b, j = 3, 2
    axes = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    pol = Policy(b, j, NetConfig(2, 32), Normalizer.empty(16 * b + 3), axes, torch.tensor([True, False]))
    fixed_output(pol.net, torch.tensor([0.3, 0.5, 0.7]).repeat(j))
    x = state(5, b)
    o = pol(x, x)
    assert o.shape == (5, j, 3)
    assert torch.allclose(o[:, 0], torch.tensor([0.0, 0.5, 0.0]).expand(5, 3))
    assert torch.allclose(o[:, 1], torch.tensor([0.3, 0.5, 0.7]).expand(5, 3))
    k = quat_identity((5, j))
    assert pol.alpha == ALPHA
    assert torch.allclose(pol.targets(o, k), pd_targets(o, k, ALPHA))
