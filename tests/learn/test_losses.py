"""Tests of the losses: exact predictions give zero world-model loss, policy gradients stop at the frozen model,
loss weights calibrate to one."""

from __future__ import annotations

import math

import pytest
import torch

from supertrack.learn.buffer import Window
from supertrack.learn.features import FeatureStats, Normalizer
from supertrack.learn.losses import (
    POLICY_TERMS,
    REG_TERMS,
    WORLD_TERMS,
    LossWeights,
    cap_window_grads,
    policy_noise,
    policy_reference_terms,
    policy_rollout,
    regulariser_reference,
    soft_alive,
    tracking_terms,
    window_grad_norms,
    world_model_loss,
    world_model_reference_terms,
)
from supertrack.learn.networks import NetConfig, Policy, WorldModel
from supertrack.math.quat import quat_from_axis_angle, quat_identity, quat_mul, quat_normalize
from supertrack.math.targets import ALPHA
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
    stats = FeatureStats(Normalizer.empty(16 * B + 3), Normalizer.empty(9 * J), Normalizer.empty(6 * B),
                         Normalizer.empty(6 * B))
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


def rollout(pol: Policy, wm: WorldModel, win: Window, sigma: float = 0.1, **levers) -> dict[str, torch.Tensor]:
    """policy_rollout on ``win`` with identity kinematic targets, its noise drawn frame by frame."""
    return policy_rollout(pol, wm, win, *identity_targets(win.kin), DT, sigma, **levers)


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


def test_policy_rollout_terms_and_gradients_stop_at_the_frozen_world_model():
    """policy_rollout returns the 8 named terms, all finite; gradients reach the policy but not a world model
    with requires_grad_(False)."""
    torch.manual_seed(0)
    wm = world_model(None)
    pol = Policy(B, J, NetConfig(2, 32), Normalizer.empty(16 * B + 3), torch.tensor([[1.0, 0, 0]] * J),
                 torch.zeros(J, dtype=torch.bool))
    wm.requires_grad_(False)
    terms = rollout(pol, wm, constant_velocity_window())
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
    terms = rollout(pol, wm, constant_velocity_window())
    terms["lpos"].backward()
    assert float(pol.net[0].weight.grad.abs().sum()) > 0


def test_policy_rollout_with_the_noise_drawn_first_is_the_loss_with_it_drawn_each_frame():
    """policy_rollout given policy_noise's whole-window draw takes the same noise, frame for frame, as
    policy_rollout drawing it frame by frame from the same seed: the same terms to the bit. policy_noise is
    [W - 1, N, J, 3] at sigma's scale."""
    torch.manual_seed(0)
    wm = world_model(None).requires_grad_(False)
    pol = Policy(B, J, NetConfig(2, 32), Normalizer.empty(16 * B + 3), torch.tensor([[1.0, 0, 0]] * J),
                 torch.zeros(J, dtype=torch.bool))
    win = constant_velocity_window()
    n, w = win.kin.pos.shape[:2]
    torch.manual_seed(1)
    per_frame = rollout(pol, wm, win)
    k_rot, k_vel = identity_targets(win.kin)
    torch.manual_seed(1)
    frames = [0.1 * torch.randn(n, J, 3) for _ in range(w - 1)]  # what the rollout drew, in its order
    torch.manual_seed(1)
    noise = policy_noise(k_vel, 0.1)
    assert noise.shape == (w - 1, n, J, 3)
    assert torch.equal(noise, torch.stack(frames))  # both scopes draw the same noise from one seed
    assert float(noise.std()) == pytest.approx(0.1, rel=0.3)
    whole = policy_rollout(pol, wm, win, k_rot, k_vel, DT, 0.1, torch.stack(frames))
    assert whole.keys() == per_frame.keys()
    assert all(torch.equal(whole[k], per_frame[k]) for k in whole)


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
    # loss_scale multiplies a term's calibrated weight: lvel x5 adds 4 of its calibrated 1; an unnamed term stays.
    assert float(w.total(terms, {"lvel": 5.0})) == pytest.approx(6.02)
    assert float(w.total(terms, {"lvel": 5.0, "lreg": 0.0})) == pytest.approx(6.01)
    # A zero term does not give an infinite weight.
    w2 = LossWeights()
    w2.calibrate({"pos": torch.tensor(0.0)})
    assert w2.weights["pos"] == pytest.approx(1e6)


def test_noisy_targets_mask_the_sum_of_offsets_and_noise():
    """The rollout's PD targets mask offsets + noise to the hinge axis (not the offsets alone, which would give the
    world model off-axis targets the gym never sends): worked case on a hinge about X."""
    axes = torch.tensor([[1.0, 0, 0], [1.0, 0, 0]])
    pol = Policy(B, J, NetConfig(2, 8), Normalizer.empty(16 * B + 3), axes, torch.tensor([True, False]))
    o = torch.zeros(1, J, 3)
    noise = torch.tensor([[[0.0, 0.3, 0.0], [0.0, 0.3, 0.0]]])
    k = quat_identity((1, J))
    t = pol.noisy_targets(o, noise, k)
    assert torch.allclose(t[0, 0], quat_identity(()), atol=1e-7)  # the hinge: noise off its axis is dropped
    angle = ALPHA * 0.3
    assert torch.allclose(t[0, 1], torch.tensor([math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0]), atol=1e-6)


def test_world_model_reference_is_constant_velocity_extrapolation():
    """The world model's weights come from a rollout with zero accelerations: zero on constant-velocity motion,
    and on any window equal to the loss of a model whose net outputs zero (identity normalisers)."""
    terms = world_model_reference_terms(constant_velocity_window(), DT)
    assert set(terms) == set(WORLD_TERMS) and all(float(v) < 1e-5 for v in terms.values())
    win = constant_velocity_window()
    bent = Window(sim=win.sim.map(lambda t: t + 0.01 * torch.randn_like(t)), kin=win.kin, target_rot=win.target_rot,
                  target_vel=win.target_vel)
    bent = Window(sim=BodyState(bent.sim.pos, bent.sim.vel, quat_normalize(bent.sim.rot), bent.sim.ang),
                  kin=win.kin, target_rot=win.target_rot, target_vel=win.target_vel)
    ref = world_model_reference_terms(bent, DT)
    with torch.no_grad():
        model_terms, _ = world_model_loss(world_model(0.0), bent, DT)
    for k in WORLD_TERMS:
        assert float(ref[k]) == pytest.approx(float(model_terms[k]), rel=1e-5)
        assert float(ref[k]) > 1e-4


def test_regulariser_reference_is_the_expectation_at_noise_size():
    """lreg and sreg references are E||o||^2 = 3 sigma^2 and E||o||_1 = 3 sigma sqrt(2/pi) for o ~ N(0, sigma^2),
    which a large sample matches; so the regularisers' weights do not depend on the policy's initial output."""
    sigma = 0.1
    ref = regulariser_reference(sigma)
    assert float(ref["lreg"]) == pytest.approx(0.03)
    assert float(ref["sreg"]) == pytest.approx(0.3 * math.sqrt(2 / math.pi))
    o = sigma * torch.randn(200_000, 3, generator=torch.Generator().manual_seed(0))
    assert float((o * o).sum(-1).mean()) == pytest.approx(float(ref["lreg"]), rel=0.01)
    assert float(o.abs().sum(-1).mean()) == pytest.approx(float(ref["sreg"]), rel=0.01)


def test_policy_reference_is_constant_velocity_extrapolation_against_the_reference():
    """The policy's reference terms extrapolate each window's first simulated state at constant velocity and
    compare it with the reference: zero where the motion is that extrapolation, the height offset where the
    simulation is 10 cm above the reference, equal to tracking_terms of the extrapolation otherwise; regularisers
    at noise size."""
    win = constant_velocity_window()
    ref = policy_reference_terms(win, DT, 0.1)
    assert set(ref) == {*POLICY_TERMS, *REG_TERMS}
    assert all(float(ref[k]) < 1e-5 for k in POLICY_TERMS)
    assert float(ref["lreg"]) == pytest.approx(0.03)
    moved = Window(sim=win.sim.map(lambda t: t.clone()), kin=win.kin, target_rot=win.target_rot,
                   target_vel=win.target_vel)
    moved.sim.pos[..., 2] += 0.1  # every body 10 cm higher: only the heights differ
    ref = policy_reference_terms(moved, DT, 0.1)
    assert float(ref["hei"]) == pytest.approx(0.1, abs=1e-5)
    assert float(ref["lpos"]) < 1e-5 and float(ref["up"]) < 1e-5
    rest = BodyState(win.sim.pos, torch.zeros_like(win.sim.vel), win.sim.rot, torch.zeros_like(win.sim.ang))
    still = Window(sim=rest, kin=win.kin, target_rot=win.target_rot, target_vel=win.target_vel)  # stands still
    frozen = BodyState(win.sim.pos[:, :1].expand_as(win.sim.pos[:, 1:]), still.sim.vel[:, 1:],
                       win.sim.rot[:, :1].expand_as(win.sim.rot[:, 1:]), still.sim.ang[:, 1:])
    ref = policy_reference_terms(still, DT, 0.1)
    expected = tracking_terms(frozen, win.kin[:, 1:])
    for k in POLICY_TERMS:
        assert float(ref[k]) == pytest.approx(float(expected[k]), rel=1e-4, abs=1e-7)
    assert float(ref["lvel"]) > 0.1


def test_soft_alive_and_the_dead_term():
    """soft_alive is near 1 on the reference, near 0 with the root 1 m low or tipped over; the dead term is the
    share of frames after the first soft fall, in [0, 1], and only with options.survival."""
    win = constant_velocity_window()
    up = soft_alive(win.sim, win.kin)
    assert up.shape == (N, W) and float(up.min()) > 0.9
    low = win.sim.map(lambda t: t.clone())
    low.pos[..., 0, 2] -= 1.0
    assert float(soft_alive(low, win.kin).max()) < 1e-6
    tipped = BodyState(win.sim.pos, win.sim.vel, quat_mul(quat_from_axis_angle(torch.tensor([1.0, 0, 0]),
                                                                                torch.tensor(math.pi / 2)),
                                                           win.sim.rot), win.sim.ang)
    assert float(soft_alive(tipped, win.kin).max()) < 0.01
    torch.manual_seed(0)
    wm = world_model(0.0).requires_grad_(False)
    pol = Policy(B, J, NetConfig(2, 32), Normalizer.empty(16 * B + 3), torch.tensor([[1.0, 0, 0]] * J),
                 torch.zeros(J, dtype=torch.bool))
    assert "dead" not in rollout(pol, wm, win)
    terms = rollout(pol, wm, win, survival=True)
    assert 0.0 <= float(terms["dead"].detach()) < 0.2


def test_window_gradient_cap_scales_outlying_windows_to_k_times_the_median():
    """Forward is the identity; backward leaves windows at or below k x the median norm alone and scales the
    others down to exactly k x the median."""
    x = torch.zeros(5, 2, requires_grad=True)
    y = cap_window_grads(x, 2.0)
    assert torch.equal(y, x)
    g = torch.tensor([[1.0, 0], [0, 1.0], [1.0, 0], [0, 100.0], [0.6, 0.8]])
    y.backward(g)
    norms = x.grad.norm(dim=1)
    assert torch.allclose(norms, torch.tensor([1.0, 1.0, 1.0, 2.0, 1.0]))
    assert torch.allclose(x.grad[3], torch.tensor([0.0, 2.0]))


def test_rollout_keeps_per_window_offset_gradients():
    """With keep_offsets, each frame's offsets keep their gradients, and window_grad_norms gives one norm per
    window; a window-gradient cap changes the gradient but not the loss."""
    torch.manual_seed(0)
    wm = world_model(None).requires_grad_(False)
    pol = Policy(B, J, NetConfig(2, 32), Normalizer.empty(16 * B + 3), torch.tensor([[1.0, 0, 0]] * J),
                 torch.zeros(J, dtype=torch.bool))
    kept: list = []
    torch.manual_seed(1)
    terms = rollout(pol, wm, constant_velocity_window(), keep_offsets=kept)
    sum(terms.values()).backward()
    assert len(kept) == W - 1
    norms = window_grad_norms(kept)
    assert norms.shape == (N,) and bool((norms > 0).all())
    torch.manual_seed(1)
    capped = rollout(pol, wm, constant_velocity_window(), window_grad_cap=1.0)
    assert float(sum(capped.values())) == pytest.approx(float(sum(terms.values())), rel=1e-6)
