"""Tests of the losses: exact predictions give zero world-model loss, policy gradients stop at the frozen model,
loss weights calibrate to one."""

from __future__ import annotations

import pytest
import torch

from supertrack.learn.buffer import Window
from supertrack.learn.features import FeatureStats, Normalizer
from supertrack.learn.losses import POLICY_TERMS, REG_TERMS, WORLD_TERMS, LossWeights, policy_loss, world_model_loss
from supertrack.learn.networks import NetConfig, Policy, WorldModel
from supertrack.math.quat import quat_from_axis_angle, quat_identity, quat_mul, quat_normalize
from supertrack.state import BodyState

N, W, B, J = 4, 8, 3, 2
DT = 1.0 / 60.0


def constant_velocity_window(seed: int = 0) -> Window:
    """Windows whose bodies move at constant linear and angular velocity (the exact zero-acceleration motion)."""
    gen = torch.Generator().manual_seed(seed)
    p0 = torch.rand(N, 1, B, 3, generator=gen) + torch.tensor([0.0, 0.0, 1.0])
    v = torch.randn(N, 1, B, 3, generator=gen)
    w = torch.randn(N, 1, B, 3, generator=gen)
    q0 = quat_normalize(torch.randn(N, 1, B, 4, generator=gen))
    i = torch.arange(W, dtype=torch.float32)[None, :, None, None]  # [1, W, 1, 1]
    speed = w.norm(dim=-1)  # [N, 1, B]
    turn = quat_from_axis_angle((w / speed[..., None]).expand(N, W, B, 3), speed * i[..., 0] * DT)
    sim = BodyState(p0 + i * DT * v, v.expand(N, W, B, 3), quat_mul(turn, q0.expand(N, W, B, 4)),
                    w.expand(N, W, B, 3))
    return Window(sim=sim, kin=sim, target_rot=quat_identity((N, W, J)), target_vel=torch.zeros(N, W, J, 3))


def world_model(bias: float | None) -> WorldModel:
    """A small world model (identity normalisers); with ``bias`` its net outputs that constant, else it is random."""
    stats = FeatureStats(Normalizer.empty(16 * B + 3), Normalizer.empty(9 * J), Normalizer.empty(6 * B))
    wm = WorldModel(B, J, NetConfig(2, 32), stats)
    if bias is not None:
        with torch.no_grad():
            wm.net[-1].weight.zero_()
            wm.net[-1].bias.fill_(bias)
    return wm


def identity_targets(kin: BodyState) -> tuple[torch.Tensor, torch.Tensor]:
    """Kinematic joint targets of a window: identity rotations and zero velocities, ``[N, W, J, ...]``."""
    lead = kin.pos.shape[:-2]
    return quat_identity((*lead, J)), torch.zeros(*lead, J, 3)


def test_world_model_loss_is_zero_for_exact_predictions():
    """A model predicting zero acceleration on constant-velocity motion has all four terms ~0, and its predictions
    are the true S_1 .. S_{W-1}."""
    win = constant_velocity_window()
    with torch.no_grad():
        terms, pred = world_model_loss(world_model(0.0), win, DT)
    assert set(terms) == set(WORLD_TERMS)
    for k, v in terms.items():
        assert float(v) < 1e-5, k
    assert pred.pos.shape == (N, W - 1, B, 3) and pred.rot.shape == (N, W - 1, B, 4)
    assert torch.allclose(pred.pos, win.sim.pos[:, 1:], atol=1e-5)


def test_world_model_loss_is_positive_for_wrong_predictions():
    """A model predicting a constant non-zero acceleration gets a positive loss on every term."""
    with torch.no_grad():
        terms, _ = world_model_loss(world_model(1.0), constant_velocity_window(), DT)
    for k, v in terms.items():
        assert float(v) > 1e-4, k


def test_policy_loss_terms_and_gradients_stop_at_the_frozen_world_model():
    """policy_loss returns the 8 named terms, all finite; gradients reach the policy but not a world model
    with requires_grad_(False)."""
    torch.manual_seed(0)
    wm = world_model(None)
    pol = Policy(B, J, NetConfig(2, 32), Normalizer.empty(16 * B + 3), torch.tensor([[1.0, 0, 0]] * J),
                 torch.zeros(J, dtype=torch.bool))
    wm.requires_grad_(False)
    terms = policy_loss(pol, wm, constant_velocity_window(), DT, 0.1, identity_targets)
    assert list(terms) == [*POLICY_TERMS, *REG_TERMS]
    assert all(torch.isfinite(v) and v.dim() == 0 for v in terms.values())
    sum(terms.values()).backward()
    assert all(p.grad is None for p in wm.parameters())
    grads = [p.grad for p in pol.parameters()]
    assert all(g is not None for g in grads)
    assert all(torch.isfinite(g).all() for g in grads)
    assert any(bool(g.abs().sum() > 0) for g in grads)
    # The first layer gets gradient through the world model, not just through the regularisers.
    pol.zero_grad(set_to_none=True)
    terms = policy_loss(pol, wm, constant_velocity_window(), DT, 0.1, identity_targets)
    terms["lpos"].backward()
    assert float(pol.net[0].weight.grad.abs().sum()) > 0


def test_loss_weights_calibrate_terms_to_one_and_regularisers_to_a_hundredth():
    """After calibrate(), each main term weighs in at 1 and each regulariser at 0.01 on the calibrating batch."""
    terms = {"lpos": torch.tensor(0.3), "lvel": torch.tensor(4.0), "lreg": torch.tensor(2.5),
             "sreg": torch.tensor(0.02)}
    w = LossWeights()
    assert not w.calibrated
    w.calibrate(terms)
    assert w.calibrated
    for k, v in terms.items():
        assert w.weights[k] * float(v) == pytest.approx(0.01 if k in REG_TERMS else 1.0)
    assert float(w.total(terms)) == pytest.approx(2.02)
    # A zero term does not give an infinite weight.
    w2 = LossWeights()
    w2.calibrate({"pos": torch.tensor(0.0)})
    assert w2.weights["pos"] == pytest.approx(1e6)
