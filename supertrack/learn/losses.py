"""World-model and policy losses (Algorithms 1 and 2), each returning its named terms.

Terms are L1 means (over batch, frames, bodies and components). Each term's weight is set once,
from the first batch and from a reference that no network shapes (``LossWeights.calibrate``): the
world model's and the policy's terms weigh 1 for constant-velocity extrapolation of the batch's
first state (against the true states, and against the reference), and the offset regularisers
weigh ``reg_scale`` for offsets of the size of the exploration noise, so that no weight depends on
how the networks start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from supertrack.learn.buffer import Window
from supertrack.learn.features import local
from supertrack.learn.networks import Policy, WorldModel, integrate
from supertrack.math.quat import quat_diff_rotvec
from supertrack.sim.terrain import Ground
from supertrack.state import BodyState

WORLD_TERMS = ("pos", "vel", "rot", "ang")
POLICY_TERMS = ("lpos", "lvel", "lrot", "lang", "hei", "up")
DRIFT_TERMS = ("rpos", "rrot")  # where the drift is seen only (paper §4.2; sim.step.sees_drift)
REG_TERMS = ("lreg", "sreg")


@dataclass
class LossWeights:
    """Weight per loss term; ``calibrated`` once set from a first batch."""

    weights: dict[str, float] = field(default_factory=dict)
    calibrated: bool = False
    reg_scale: float = 0.01  # regularisers relative to the other terms

    def calibrate(self, terms: dict[str, Tensor]) -> None:
        """``w = 1 / value`` of each reference term; regularisers ``reg_scale`` of that."""
        for k, v in terms.items():
            base = 1.0 / max(float(v.detach()), 1e-6)
            self.weights[k] = base * self.reg_scale if k in REG_TERMS else base
        self.calibrated = True

    def total(self, terms: dict[str, Tensor], scale: dict[str, float] | None = None) -> Tensor:
        """The weighted sum of ``terms``, each weight times its ``scale`` (default 1)."""
        scale = scale or {}
        return sum(self.weights.get(k, 1.0) * scale.get(k, 1.0) * v for k, v in terms.items())


def constant_velocity_frame(model: WorldModel, x: BodyState, t_rot: Tensor, t_vel: Tensor, dt: float) -> BodyState:
    """A world-model frame without the model: zero accelerations (the weights' reference)."""
    return integrate(x, torch.zeros_like(x.vel), torch.zeros_like(x.ang), dt)


def world_model_reference_terms(win: Window, dt: float) -> dict[str, Tensor]:
    """The world model's terms for constant-velocity extrapolation of ``win``."""
    with torch.no_grad():
        return world_model_loss(None, win, dt, constant_velocity_frame)[0]


def regulariser_reference(sigma: float) -> dict[str, Tensor]:
    """``lreg`` and ``sreg`` per joint for offsets ``~ N(0, sigma^2)`` in each of 3 components:
    ``E||o||^2 = 3 sigma^2``, ``E||o||_1 = 3 sigma sqrt(2 / pi)``."""
    return {"lreg": torch.tensor(3 * sigma**2), "sreg": torch.tensor(3 * sigma * math.sqrt(2 / math.pi))}


def policy_reference_terms(win: Window, dt: float, sigma: float, ground: Ground | None = None,
                           drift: bool = False) -> dict[str, Tensor]:
    """The policy's terms for constant-velocity extrapolation of each window's first simulated state
    against the reference, and the regularisers at offsets of the noise's size.

    (Weights from plain PD's recorded error instead, small in the first frames after a
    reference-state start, weigh local positions and rotations 4 to 6 times more against heights:
    measured slower to learn, docs/results.md.)
    """
    with torch.no_grad():
        _, pred = world_model_loss(None, win, dt, constant_velocity_frame)
        return {**tracking_terms(pred, win.kin[:, 1:], ground, drift), **regulariser_reference(sigma)}


def tracking_terms(pred: BodyState, kin: BodyState, ground: Ground | None = None,
                   drift: bool = False) -> dict[str, Tensor]:
    """The six local terms of Algorithm 2: ``Local(P)`` against ``Local(K)``, ``[N, W, B]`` each. On rough
    ``ground`` the heights are above it. With ``drift`` (:func:`~supertrack.sim.step.sees_drift`), the two
    drift terms of §4.2 join them: ``rpos``, the world distance (L1) between the roots, and ``rrot``, the
    rotation between them (a rotation vector's L1)."""
    p, k = local(pred, ground), local(kin, ground)
    terms = {
        "lpos": (p.pos_l - k.pos_l).abs().mean(),
        "lvel": (p.vel_l - k.vel_l).abs().mean(),
        "lrot": (p.rot_l - k.rot_l).abs().mean(),
        "lang": (p.ang_l - k.ang_l).abs().mean(),
        "hei": (p.height - k.height).abs().mean(),
        "up": (p.up_l - k.up_l).abs().mean(),
    }
    if drift:
        terms["rpos"] = (pred.pos[..., 0, :] - kin.pos[..., 0, :]).abs().mean()
        terms["rrot"] = quat_diff_rotvec(pred.rot[..., 0, :], kin.rot[..., 0, :]).abs().mean()
    return terms


def policy_frame(policy: Policy, model: WorldModel, x: BodyState, k_next: BodyState, k_rot: Tensor,
                 k_vel: Tensor, noise: Tensor, dt: float) -> tuple[BodyState, Tensor]:
    """One frame of Algorithm 2: offsets, noisy PD targets, world-model step. Returns ``(P', o)``."""
    o = policy(x, k_next)
    return model.step(x, policy.noisy_targets(o, noise, k_rot), k_vel, dt), o


def world_model_frame(model: WorldModel, x: BodyState, t_rot: Tensor, t_vel: Tensor, dt: float) -> BodyState:
    """One frame of Algorithm 1."""
    return model.step(x, t_rot, t_vel, dt)


def world_terms(pred: BodyState, true: BodyState) -> dict[str, Tensor]:
    """The four world-space terms of Algorithm 1, L1 of ``pred`` against ``true`` (``[N, W, B]`` each)."""
    return {
        "pos": (pred.pos - true.pos).abs().mean(),
        "vel": (pred.vel - true.vel).abs().mean(),
        "rot": quat_diff_rotvec(pred.rot, true.rot).abs().mean(),
        "ang": (pred.ang - true.ang).abs().mean(),
    }


def world_model_loss(model: WorldModel, win: Window, dt: float, frame=world_model_frame,
                     terms=world_terms) -> tuple[dict[str, Tensor], BodyState]:
    """Algorithm 1: from the true ``S_0`` roll the model with the recorded targets over the window.

    Returns the terms ``pos, vel, rot, ang`` (L1 against the true states ``S_1 .. S_{W-1}``) and the
    predicted states ``[N, W-1, B]``. ``frame`` and ``terms`` may be compiled versions of
    :func:`world_model_frame` and :func:`world_terms`.
    """
    sim = win.sim
    w = sim.pos.shape[1]
    x = sim[:, 0]
    preds = []
    for i in range(w - 1):
        x = frame(model, x, win.target_rot[:, i], win.target_vel[:, i], dt)
        preds.append(x)
    pred = BodyState.stack(preds, dim=1)
    return terms(pred, sim[:, 1:]), pred


def frame_noise(k_vel: Tensor, sigma: float) -> Tensor:
    """One frame's noise on the offsets, ``[N, J, 3]`` for ``k_vel [N, W, J, 3]``."""
    return sigma * torch.randn(k_vel.shape[0], *k_vel.shape[2:], device=k_vel.device)


def policy_noise(k_vel: Tensor, sigma: float) -> Tensor:
    """The offsets' noise of a whole window at once, ``[W - 1, N, J, 3]`` for ``k_vel [N, W, J, 3]``
    (frame ``i`` of the rollout takes ``[i]``): what a compiled window (:func:`policy_rollout`)
    is given, drawn outside it, frame after frame as the rollout would draw it itself."""
    return torch.stack([frame_noise(k_vel, sigma) for _ in range(k_vel.shape[1] - 1)])


def policy_rollout(policy: Policy, model: WorldModel, win: Window, k_rot: Tensor, k_vel: Tensor, dt: float,
                   sigma: float, noise: Tensor | None = None, frame=policy_frame, track=tracking_terms,
                   window_grad_cap: float = 0.0, survival: bool = False,
                   keep_offsets: list | None = None) -> dict[str, Tensor]:
    """Algorithm 2: from the true ``S_0`` the policy acts through the (frozen) world model, given the
    window's kinematic joint rotations and velocities (``k_rot [N, W, J, 4]``, ``k_vel [N, W, J, 3]``,
    :func:`~supertrack.character.reference.joint_targets`) and, optionally, its noise (``[W - 1, N, J,
    3]``, :func:`policy_noise`; None: ``sigma`` x a fresh draw each frame). Returns the tracking terms
    (the six local ones, and the two drift terms with the policy's ``drift``), the two offset regularisers, and
    ``dead`` with ``survival``. ``frame`` and ``track`` may be compiled versions of
    :func:`policy_frame` and :func:`tracking_terms`; with the noise given it is one pure function of its
    tensors, which ``torch.compile`` can take whole (``compile_scope=window``).

    The rollout's levers, off by default (Algorithm 2 as the paper has it): ``window_grad_cap``, the
    gradient flowing back into each frame's state capped, window by window, at this multiple of the
    batch's median window (0: off); ``survival``, the ``dead`` term, the share of imagined frames after
    the character has "fallen" by a soft rule (:func:`soft_alive`); ``keep_offsets``, a list that
    receives each frame's offsets with their gradients retained, for per-window gradient norms."""
    kin = win.kin
    w = kin.pos.shape[1]
    x = win.sim[:, 0]
    preds, offsets = [], []
    for i in range(w - 1):
        if window_grad_cap > 0 and i > 0:
            x = x.map(lambda t: cap_window_grads(t, window_grad_cap))
        n_i = frame_noise(k_vel, sigma) if noise is None else noise[i]
        x, o = frame(policy, model, x, kin[:, i + 1], k_rot[:, i + 1], k_vel[:, i + 1], n_i, dt)
        if keep_offsets is not None and o.requires_grad:
            o.retain_grad()
            keep_offsets.append(o)
        preds.append(x)
        offsets.append(o)
    pred = BodyState.stack(preds, dim=1)
    o = torch.stack(offsets, dim=1)
    terms = {
        **track(pred, kin[:, 1:], policy.ground, policy.drift),
        "lreg": (o * o).sum(-1).mean(),
        "sreg": o.abs().sum(-1).mean(),
    }
    if survival:
        terms["dead"] = 1.0 - torch.cumprod(soft_alive(pred, kin[:, 1:]), dim=1).mean()
    return terms


def soft_alive(pred: BodyState, kin: BodyState, height_m: float = 0.25, height_soft: float = 0.05,
               tilt: float = 0.3, tilt_soft: float = 0.1) -> Tensor:
    """How "up" each imagined frame is, in (0, 1): ``sigmoid`` of the root height error against
    ``height_m`` times ``sigmoid`` of the tilt error (``1 - cos`` between the two root frames' up
    vectors, 0.3 is about 45 degrees) against ``tilt``. ``[N, W, B] -> [N, W]``."""
    dh = (pred.pos[..., 0, 2] - kin.pos[..., 0, 2]).abs()
    cos = (local(pred).up_l * local(kin).up_l).sum(-1)
    return torch.sigmoid((height_m - dh) / height_soft) * torch.sigmoid((tilt - (1.0 - cos)) / tilt_soft)


class _CapRows(torch.autograd.Function):
    """Identity forward; backward scales each row's gradient down to ``k`` x the rows' median norm."""

    @staticmethod
    def forward(ctx, x: Tensor, k: float) -> Tensor:
        ctx.k = k
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g: Tensor):
        norm = g.reshape(g.shape[0], -1).norm(dim=1)  # [N]
        cap = ctx.k * norm.median()
        scale = torch.where(norm > cap, cap / norm.clamp_min(1e-30), torch.ones_like(norm))
        return g * scale.reshape(-1, *([1] * (g.dim() - 1))), None


def cap_window_grads(x: Tensor, k: float) -> Tensor:
    """``x [N, ...]`` unchanged; the gradient through it capped per window (row) at ``k`` x median."""
    return _CapRows.apply(x, k)


def window_grad_norms(offsets: list[Tensor]) -> Tensor:
    """Per-window norm of the loss's gradient on the offsets of all frames, ``[N]`` (after backward)."""
    grads = [o.grad for o in offsets if o.grad is not None]
    if not grads:
        return torch.zeros(0)
    g = torch.stack(grads, dim=1)  # [N, W-1, J, 3]
    return g.reshape(g.shape[0], -1).norm(dim=1)
