"""The world model W and the policy Pi (paper §3.4, §3.5), and the integrator of eq. (8)-(12)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from supertrack.learn.features import DRIFT_FEATURES, FeatureStats, Normalizer, local, root_drift, target_features
from supertrack.math.quat import quat_exp, quat_mul, quat_normalize, quat_rotate
from supertrack.math.targets import ALPHA, mask_hinges, masked_pd_targets, pd_targets
from supertrack.sim.terrain import Ground
from supertrack.state import BodyState


@dataclass
class NetConfig:
    """An MLP: ``layers`` hidden layers of ``units`` ELU units."""

    layers: int = 3
    units: int = 256


def mlp(inputs: int, outputs: int, cfg: NetConfig) -> nn.Sequential:
    dims = [inputs] + [cfg.units] * cfg.layers
    mods: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        mods += [nn.Linear(a, b), nn.ELU()]
    mods.append(nn.Linear(dims[-1], outputs))
    return nn.Sequential(*mods)


def integrate(x: BodyState, acc: Tensor, ang_acc: Tensor, dt: float) -> BodyState:
    """Semi-implicit Euler, eq. (8)-(12): velocities first, then positions and rotations.

    ``acc``, ``ang_acc``: world-frame ``[..., B, 3]``.
    """
    vel = x.vel + dt * acc
    ang = x.ang + dt * ang_acc
    pos = x.pos + dt * vel
    rot = quat_normalize(quat_mul(quat_exp(0.5 * dt * ang), x.rot))
    return BodyState(pos, vel, rot, ang)


def integrate_velocities(x: BodyState, vel: Tensor, ang: Tensor, dt: float) -> BodyState:
    """The step of a velocity world model: the next velocities given, positions and rotations
    integrated with them as in :func:`integrate` (which is this with ``vel = x.vel + dt acc``).

    ``vel``, ``ang``: world-frame ``[..., B, 3]``.
    """
    pos = x.pos + dt * vel
    rot = quat_normalize(quat_mul(quat_exp(0.5 * dt * ang), x.rot))
    return BodyState(pos, vel, rot, ang)


PREDICTS = ("acceleration", "velocity")  # what the world model's network outputs


class WorldModel(nn.Module):
    """Predicts per-body accelerations (or, with ``predicts="velocity"``, the next velocities: the
    paper's §6 comparison) in the root frame from ``[Local(P), T]``."""

    def __init__(self, bodies: int, joints: int, cfg: NetConfig, stats: FeatureStats,
                 predicts: str = "acceleration", ground: Ground | None = None):
        """``ground``: rough ground, whose heights under the bodies ``Local(P)`` then gives (§4.2)."""
        super().__init__()
        if predicts not in PREDICTS:
            raise ValueError(f"predicts={predicts!r}: one of {list(PREDICTS)}")
        self.bodies = bodies
        self.predicts = predicts
        self.state_norm = stats.state
        self.target_norm = stats.target
        if predicts == "acceleration":
            self.accel_norm = stats.accel
        else:
            self.vel_norm = stats.vel
        self.ground = ground
        self.net = mlp(16 * bodies + 3 + 9 * joints, 6 * bodies, cfg)

    def forward(self, x: BodyState, target_rot: Tensor, target_vel: Tensor) -> tuple[Tensor, Tensor]:
        """World-frame accelerations ``(acc, ang_acc)`` (velocity model: next velocities ``(vel, ang)``),
        each ``[..., B, 3]``."""
        inp = torch.cat((self.state_norm(local(x, self.ground).flat()),
                         self.target_norm(target_features(target_rot, target_vel))), dim=-1)
        norm = self.accel_norm if self.predicts == "acceleration" else self.vel_norm
        out = norm.inverse(self.net(inp))  # [..., 6 B], root frame
        lead = out.shape[:-1]
        out = out.reshape(*lead, 2, self.bodies, 3)
        root_rot = x.rot[..., :1, :].expand(*lead, self.bodies, 4)
        return quat_rotate(root_rot, out[..., 0, :, :]), quat_rotate(root_rot, out[..., 1, :, :])

    def step(self, x: BodyState, target_rot: Tensor, target_vel: Tensor, dt: float) -> BodyState:
        """The next state: predict accelerations (or velocities) and integrate."""
        lin, ang = self(x, target_rot, target_vel)
        if self.predicts == "acceleration":
            return integrate(x, lin, ang, dt)
        return integrate_velocities(x, lin, ang, dt)


class Policy(nn.Module):
    """PD offsets ``o [..., J, 3]`` from ``[Local(S), Local(K_next)]`` (with ``drift``, also the roots' drift,
    :func:`~supertrack.learn.features.root_drift`); hinge offsets on their axis."""

    def __init__(self, bodies: int, joints: int, cfg: NetConfig, state_norm: Normalizer,
                 hinge_axes: Tensor, hinge_mask: Tensor, alpha: float = ALPHA, init_scale: float = 1.0,
                 absolute: bool = False, ground: Ground | None = None, drift: bool = False):
        """``init_scale`` multiplies the last layer's initial weights (and, unless it is 1, zeroes its bias),
        so that a small value starts the policy near plain PD (zero offsets). ``absolute``: the outputs
        are the targets themselves, not offsets from the mocap (``gym.targets=absolute``). ``ground``:
        (§4.2, :func:`~supertrack.sim.step.policy_ground`) heights above it. ``drift``
        (:func:`~supertrack.sim.step.sees_drift`): the drift of the simulated root from the reference's too."""
        super().__init__()
        self.joints = joints
        self.alpha = alpha
        self.absolute = absolute
        self.state_norm = state_norm
        self.register_buffer("hinge_axes", hinge_axes.clone().float())
        self.register_buffer("hinge_mask", hinge_mask.clone())
        self.ground = ground
        self.drift = drift
        self.net = mlp(2 * (16 * bodies + 3) + (DRIFT_FEATURES if self.drift else 0), 3 * joints, cfg)
        if init_scale != 1.0:
            with torch.no_grad():
                self.net[-1].weight.mul_(init_scale)
                self.net[-1].bias.zero_()

    def features(self, sim: BodyState, kin_next: BodyState) -> Tensor:
        """The network input ``[..., 2 (16 B + 3)]``: normalised ``Local(S)`` and ``Local(K_next)`` (with
        ``drift``, then ``root_drift(S, K_next)`` ``[..., 9]``)."""
        g = self.ground
        parts = [self.state_norm(local(sim, g).flat()), self.state_norm(local(kin_next, g).flat())]
        if self.drift:
            parts.append(root_drift(sim, kin_next))
        return torch.cat(parts, dim=-1)

    def forward(self, sim: BodyState, kin_next: BodyState) -> Tensor:
        inp = self.features(sim, kin_next)
        o = self.net(inp).reshape(*inp.shape[:-1], self.joints, 3)
        return self.mask(o)

    def mask(self, offsets: Tensor) -> Tensor:
        """Hinge offsets projected on their axis, ``[..., J, 3]``."""
        return mask_hinges(offsets, self.hinge_axes, self.hinge_mask)

    def targets(self, offsets: Tensor, kin_rot: Tensor) -> Tensor:
        """PD target rotations ``exp(alpha/2 o) (x) k`` (``exp(alpha/2 o)`` with absolute targets), unmasked."""
        return pd_targets(offsets, kin_rot, self.alpha, self.absolute)

    def noisy_targets(self, offsets: Tensor, noise: Tensor, kin_rot: Tensor) -> Tensor:
        """The PD targets of ``offsets + noise`` with the sum masked to the hinge axes, as the gym
        sends them (the gym masks what its policy and noise give together)."""
        return masked_pd_targets(offsets + noise, kin_rot, self.hinge_axes, self.hinge_mask, self.alpha, self.absolute)
