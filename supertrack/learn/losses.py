"""World-model and policy losses (Algorithms 1 and 2), each returning its named terms.

Terms are L1 means (over batch, frames, bodies and components); the weights of each term are set
from the first batch so that every term starts at about 1 (``LossWeights.calibrate``), the offset
regularisers two orders of magnitude smaller.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from supertrack.learn.buffer import Window
from supertrack.learn.features import local
from supertrack.learn.networks import Policy, WorldModel
from supertrack.math.quat import quat_diff_rotvec
from supertrack.state import BodyState

WORLD_TERMS = ("pos", "vel", "rot", "ang")
POLICY_TERMS = ("lpos", "lvel", "lrot", "lang", "hei", "up")
REG_TERMS = ("lreg", "sreg")


@dataclass
class LossWeights:
    """Weight per loss term; ``calibrated`` once set from a first batch."""

    weights: dict[str, float] = field(default_factory=dict)
    calibrated: bool = False
    reg_scale: float = 0.01  # regularisers relative to the other terms

    def calibrate(self, terms: dict[str, Tensor]) -> None:
        """``w = 1 / value`` of each term on this batch; regularisers ``reg_scale`` of that."""
        for k, v in terms.items():
            base = 1.0 / max(float(v.detach()), 1e-6)
            self.weights[k] = base * self.reg_scale if k in REG_TERMS else base
        self.calibrated = True

    def total(self, terms: dict[str, Tensor]) -> Tensor:
        return sum(self.weights.get(k, 1.0) * v for k, v in terms.items())


def policy_frame(policy: Policy, model: WorldModel, x: BodyState, k_next: BodyState, k_rot: Tensor,
                 k_vel: Tensor, noise: Tensor, dt: float) -> tuple[BodyState, Tensor]:
    """One frame of Algorithm 2: offsets, noisy PD targets, world-model step. Returns ``(P', o)``."""
    o = policy(x, k_next)
    t_rot = policy.targets(o + noise, k_rot)
    return model.step(x, t_rot, k_vel, dt), o


def world_model_frame(model: WorldModel, x: BodyState, t_rot: Tensor, t_vel: Tensor, dt: float) -> BodyState:
    """One frame of Algorithm 1."""
    return model.step(x, t_rot, t_vel, dt)


def world_model_loss(model: WorldModel, win: Window, dt: float,
                     frame=world_model_frame) -> tuple[dict[str, Tensor], BodyState]:
    """Algorithm 1: from the true ``S_0`` roll the model with the recorded targets over the window.

    Returns the terms ``pos, vel, rot, ang`` (L1 against the true states ``S_1 .. S_{W-1}``) and the
    predicted states ``[N, W-1, B]``.
    """
    sim = win.sim
    w = sim.pos.shape[1]
    x = sim[:, 0]
    preds = []
    for i in range(w - 1):
        x = frame(model, x, win.target_rot[:, i], win.target_vel[:, i], dt)
        preds.append(x)
    pred = BodyState.stack(preds, dim=1)
    true = sim[:, 1:]
    terms = {
        "pos": (pred.pos - true.pos).abs().mean(),
        "vel": (pred.vel - true.vel).abs().mean(),
        "rot": quat_diff_rotvec(pred.rot, true.rot).abs().mean(),
        "ang": (pred.ang - true.ang).abs().mean(),
    }
    return terms, pred


def policy_loss(policy: Policy, model: WorldModel, win: Window, dt: float, sigma: float,
                kin_targets, frame=policy_frame) -> dict[str, Tensor]:
    """Algorithm 2: from the true ``S_0`` the policy acts through the (frozen) world model.

    ``kin_targets(kin) -> (joint_rot, joint_vel)`` gives the kinematic joint rotations and
    velocities of the window's kinematic states. Returns the six local terms and the two offset
    regularisers.
    """
    kin = win.kin
    w = kin.pos.shape[1]
    k_rot, k_vel = kin_targets(kin)  # [N, W, J, 4], [N, W, J, 3]
    x = win.sim[:, 0]
    preds, offsets = [], []
    for i in range(w - 1):
        noise = sigma * torch.randn(*k_vel.shape[:1], *k_vel.shape[2:], device=k_vel.device)
        x, o = frame(policy, model, x, kin[:, i + 1], k_rot[:, i + 1], k_vel[:, i + 1], noise, dt)
        preds.append(x)
        offsets.append(o)
    p = local(BodyState.stack(preds, dim=1))
    k = local(kin[:, 1:])
    o = torch.stack(offsets, dim=1)
    return {
        "lpos": (p.pos - k.pos).abs().mean(),
        "lvel": (p.vel - k.vel).abs().mean(),
        "lrot": (p.rot - k.rot).abs().mean(),
        "lang": (p.ang - k.ang).abs().mean(),
        "hei": (p.height - k.height).abs().mean(),
        "up": (p.up - k.up).abs().mean(),
        "lreg": (o * o).sum(-1).mean(),
        "sreg": o.abs().sum(-1).mean(),
    }
