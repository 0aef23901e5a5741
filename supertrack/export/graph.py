"""The control path of a trained policy as one PyTorch module that traces to plain ONNX ops.

:class:`ExportedPolicy` takes what an engine has, the world-space rigid-body state of the simulated
character S and of the kinematic target K (the reference pose of the *next* control frame), and
returns the PD targets: ``Local(S)``, ``Local(K)``, the normaliser, the MLP, the hinge mask, the
kinematic joint rotations and velocities of K (:func:`~supertrack.character.reference.joint_targets`)
and ``t = exp(alpha/2 o) (x) k_t`` are all inside, with the quaternion maths written as constant
matrix products and element-wise ops that exist at :data:`OPSET`. :func:`reference_targets` is the
same function the way the gym computes it, for parity checks.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

from supertrack.character.character import Character
from supertrack.character.reference import joint_targets
from supertrack.learn.networks import Policy
from supertrack.math.quat import quat_conj, quat_mul, quat_normalize, quat_to_matrix
from supertrack.math.targets import masked_pd_targets
from supertrack.state import BodyState

OPSET = 17  # the ONNX opset the graph is written at

_PAIRS = [(a, b) for a in range(4) for b in range(a, 4)]  # the 10 products q_a q_b, a <= b


def _hamilton(conj_first: bool = False) -> Tensor:
    """``H [16, 4]``: ``a (x) b = vec(a b^T) @ H`` (``conj(a) (x) b`` if ``conj_first``), ``vec`` index ``4 i + k``."""
    eye = torch.eye(4, dtype=torch.float64)
    a = quat_conj(eye) if conj_first else eye
    return quat_mul(a[:, None, :].expand(4, 4, 4), eye[None, :, :].expand(4, 4, 4)).reshape(16, 4)


def _outer_selectors() -> tuple[Tensor, Tensor]:
    """``SA, SB [4, 16]``: ``(a @ SA) * (b @ SB) = vec(a b^T)``."""
    sa, sb = torch.zeros(4, 16, dtype=torch.float64), torch.zeros(4, 16, dtype=torch.float64)
    for i in range(4):
        for k in range(4):
            sa[i, 4 * i + k] = sb[k, 4 * i + k] = 1.0
    return sa, sb


def _rotation_form() -> tuple[Tensor, Tensor, Tensor]:
    """``EA, EB [4, 10]``, ``C [10, 9]``: ``quat_to_matrix(q).flatten() = ((q @ EA) * (q @ EB)) @ C + I``
    for any ``q`` (the matrix is quadratic in ``q``; ``C`` is read off ``quat_to_matrix`` itself)."""
    eye = torch.eye(4, dtype=torch.float64)
    base = quat_to_matrix(torch.zeros(4, dtype=torch.float64)).reshape(9)  # the identity
    quad = lambda q: quat_to_matrix(q).reshape(9) - base
    ea, eb = torch.zeros(4, 10, dtype=torch.float64), torch.zeros(4, 10, dtype=torch.float64)
    c = torch.zeros(10, 9, dtype=torch.float64)
    for p, (a, b) in enumerate(_PAIRS):
        ea[a, p] = eb[b, p] = 1.0
        c[p] = quad(eye[a]) if a == b else quad(eye[a] + eye[b]) - quad(eye[a]) - quad(eye[b])
    return ea, eb, c


def _hinge_projections(character: Character) -> Tensor:
    """``P [J, 3, 3]``: ``a a^T`` for a hinge about ``a``, the identity for a ball joint."""
    p = torch.eye(3, dtype=torch.float64).repeat(character.num_joints, 1, 1)
    for k, d in enumerate(character.joint_dofs[1:]):
        if d == "hinge":
            a = character.hinge_axes[k + 1].double()
            p[k] = a[:, None] * a[None, :]
    return p


class ShiftedEluMlp(nn.Module):
    """A :func:`~supertrack.learn.networks.mlp` computing ``ELU(x) + 1 = relu(x) + exp(min(x, 0))``, the
    ``- 1`` folded into the next layer's bias: the same function, but ONNX Runtime's ``Elu`` kernel
    takes ~3x longer than these element-wise ops at batch 64 (measured in ORT 1.32, x86)."""

    def __init__(self, net: nn.Sequential):
        super().__init__()
        mods = list(net)
        acts, linears = mods[1::2], mods[0::2]
        if not all(isinstance(m, nn.Linear) for m in linears) or not all(
                isinstance(m, nn.ELU) and m.alpha == 1.0 for m in acts) or len(linears) != len(acts) + 1:
            raise ValueError("expected Linear, ELU, ..., Linear")
        self.layers = nn.ModuleList(copy.deepcopy(m).float() for m in linears)
        with torch.no_grad():
            for lin in self.layers[1:]:
                lin.bias.sub_(lin.weight.sum(1))

    def forward(self, x: Tensor) -> Tensor:
        x = self.layers[0](x)
        for lin in self.layers[1:]:
            x = lin(torch.relu(x) + torch.exp(torch.clamp_max(x, 0.0)))
        return x


class ExportedPolicy(nn.Module):
    """Body states in, PD targets out: the function that goes into the ONNX file.

    ``forward(sim_pos [N, B, 3], sim_vel, sim_rot [N, B, 4], sim_ang, kin_pos, kin_vel, kin_rot, kin_ang)
    -> (target_rot [N, J, 4], target_vel [N, J, 3])``; world frame, w-x-y-z quaternions; ``kin_*`` is
    the kinematic target K_{t+1}. ``target_rot``: each joint's rotation (body ``j+1`` in its parent's
    frame); ``target_vel``: the kinematic joint velocity in the child body's frame (zero if the run
    trained without target velocities).

    The same function as :func:`reference_targets` (``pd_targets(policy(S, K), joint_targets(K))``,
    which the parity tests hold it to), written for a small and fast graph: S and K go through
    ``Local`` together; rotation matrices and quaternion products are bilinear forms, i.e. products
    of selected components with constant matrices, so that nearly every op is a 2-D matrix product
    or an element-wise op on equal shapes; the hinge masks and ``alpha / 2`` are folded into
    constants and the last layer; ELU as in :class:`ShiftedEluMlp`. About 120 ONNX nodes instead of
    the ~1,500 that tracing the training code gives (batch-1 latency is mostly per-node overhead).
    """

    def __init__(self, policy: Policy, character: Character, target_velocity: bool = True):
        super().__init__()
        self.character = character
        self.bodies = b = character.num_bodies
        self.joints = j = character.num_joints
        self.target_velocity = target_velocity
        f64 = torch.float64
        norm = policy.state_norm
        self.register_buffer("mean", torch.cat((norm.mean, norm.mean)).float())
        self.register_buffer("std", torch.cat((norm.std, norm.std)).float())
        ea, eb, c = _rotation_form()
        self.register_buffer("rot_a", ea.float())
        self.register_buffer("rot_b", eb.float())
        self.register_buffer("rot_c", c.float())
        self.register_buffer("rot_i", torch.eye(3).reshape(9))
        cols = torch.zeros(9, 6, dtype=f64)  # row-major matrix -> (x column, y column)
        for k, idx in enumerate((0, 3, 6, 1, 4, 7)):
            cols[idx, k] = 1.0
        self.register_buffer("cols", cols.float())
        sa, sb = _outer_selectors()
        self.register_buffer("out_a", sa.float())
        self.register_buffer("out_b", sb.float())
        self.register_buffer("mul", _hamilton().float())
        # Kinematic joint rotations: parent and child components picked from kin_rot [N, 4 B], their
        # products conj(parent) (x) child per joint, the hinges' vector part projected on the axis.
        proj = _hinge_projections(character)  # [J, 3, 3]
        proj4 = torch.zeros(j, 4, 4, dtype=f64)
        proj4[:, 0, 0] = 1.0
        proj4[:, 1:, 1:] = proj
        pick_p, pick_c = torch.zeros(4 * b, 16 * j, dtype=f64), torch.zeros(4 * b, 16 * j, dtype=f64)
        pick_rel = torch.zeros(3 * b, 9 * j, dtype=f64)  # (child - parent) angular velocity, tiled
        vel_sum = torch.zeros(9 * j, 3 * j, dtype=f64)  # sum_k R[k, a] rel_k, then the hinge projection
        for k, par in enumerate(character.body_parents[1:]):
            child = k + 1
            pick_p[4 * par: 4 * par + 4, 16 * k: 16 * k + 16] = sa
            pick_c[4 * child: 4 * child + 4, 16 * k: 16 * k + 16] = sb
            for r in range(3):
                for a in range(3):
                    pick_rel[3 * child + r, 9 * k + 3 * r + a] += 1.0
                    pick_rel[3 * par + r, 9 * k + 3 * r + a] -= 1.0
                    for o in range(3):
                        vel_sum[9 * k + 3 * r + a, 3 * k + o] = proj[k, o, a]
        joint_mul = torch.block_diag(*[_hamilton(conj_first=True) @ proj4[k].T for k in range(j)])
        self.register_buffer("pick_p", pick_p.float())
        self.register_buffer("pick_c", pick_c.float())
        self.register_buffer("joint_mul", joint_mul.float())  # [16 J, 4 J]
        self.register_buffer("pick_rel", pick_rel.float())
        self.register_buffer("vel_sum", vel_sum.float())
        # The network, with the offsets' hinge mask (policy.hinge_*) and alpha / 2 folded into its last layer.
        self.net = ShiftedEluMlp(policy.net).eval()
        pol_proj = torch.eye(3, dtype=f64).repeat(j, 1, 1)
        axes = policy.hinge_axes.double()
        for k in range(j):
            if bool(policy.hinge_mask[k]):
                pol_proj[k] = axes[k][:, None] * axes[k][None, :]
        fold = 0.5 * float(policy.alpha) * torch.block_diag(*pol_proj)  # [3 J, 3 J]
        last = self.net.layers[-1]
        with torch.no_grad():
            last.weight.copy_((fold @ last.weight.double()).float())
            last.bias.copy_((fold @ last.bias.double()).float())

    def forward(self, sim_pos: Tensor, sim_vel: Tensor, sim_rot: Tensor, sim_ang: Tensor, kin_pos: Tensor,
                kin_vel: Tensor, kin_rot: Tensor, kin_ang: Tensor) -> tuple[Tensor, Tensor]:
        b, j = self.bodies, self.joints
        pos = torch.cat((sim_pos, kin_pos), 1).reshape(-1, 2, b, 3)  # [N, 2, B, 3]: S then K
        vel = torch.cat((sim_vel, kin_vel), 1).reshape(-1, 2, b, 3)
        ang = torch.cat((sim_ang, kin_ang), 1).reshape(-1, 2, b, 3)
        q = torch.cat((sim_rot, kin_rot), 1).reshape(-1, 4)  # [N 2 B, 4]
        mat = torch.matmul(torch.matmul(q, self.rot_a) * torch.matmul(q, self.rot_b), self.rot_c) + self.rot_i
        mat4 = mat.reshape(-1, 2, b, 9)  # row-major rotation matrices
        root = mat4[:, :, 0]  # [N, 2, 9]
        cols = torch.matmul(mat, self.cols).reshape(-1, 2, 2 * b, 3)  # x and y columns of each body
        vec = torch.cat((pos - pos[:, :, :1], vel, cols, ang), 2).reshape(-1, 5 * b, 3)  # world frame
        loc = torch.matmul(vec, root.reshape(-1, 3, 3)).reshape(-1, 2, 15 * b)  # v^T R0 = (R0^T v)^T
        feats = torch.cat((loc, pos[..., 2], root[..., 6:9]), -1)  # + heights, + up (R0^T z = R0's row 2)
        x = (feats.reshape(-1, 2 * (16 * b + 3)) - self.mean) / self.std  # [Local(S), Local(K)], normalised
        half = self.net(x).reshape(-1, j, 3)  # alpha/2 * hinge-masked offsets
        angle = half.norm(dim=-1, keepdim=True)
        expo = torch.cat((torch.cos(angle), torch.sin(angle) / angle.clamp_min(1e-12) * half), -1)
        # Kinematic joint rotations conj(parent) (x) child, hinges on their axis: [N, J, 4].
        kq = kin_rot.reshape(-1, 4 * b)
        k_rot = torch.matmul(torch.matmul(kq, self.pick_p) * torch.matmul(kq, self.pick_c), self.joint_mul)
        k_rot = k_rot.reshape(-1, 4)
        k_rot = k_rot / k_rot.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        target = torch.matmul(torch.matmul(expo.reshape(-1, 4), self.out_a) * torch.matmul(k_rot, self.out_b),
                              self.mul)  # exp(alpha/2 o) (x) k
        target = (target / target.norm(dim=-1, keepdim=True).clamp_min(1e-9)).reshape(-1, j, 4)
        if not self.target_velocity:
            return target, torch.zeros_like(kin_ang[:, 1:])
        # Kinematic joint velocities: R_child^T (w_child - w_parent), hinges on their axis: [N, J, 3].
        rel = torch.matmul(kin_ang.reshape(-1, 3 * b), self.pick_rel)  # [N, 9 J]
        child = mat4[:, 1, 1:].reshape(-1, 9 * j)
        return target, torch.matmul(rel * child, self.vel_sum).reshape(-1, j, 3)


def reference_targets(policy: Policy, character: Character, sim: BodyState, kin: BodyState,
                      target_velocity: bool = True) -> tuple[Tensor, Tensor]:
    """What :class:`ExportedPolicy` computes, the way the gym computes it (for parity checks)."""
    with torch.no_grad():
        k_rot, k_vel = joint_targets(character, kin)
        target = quat_normalize(masked_pd_targets(policy(sim, kin), k_rot, character.hinge_axes[1:].to(kin.rot),
                                                  character.hinge_mask, policy.alpha))
    return target, (k_vel if target_velocity else torch.zeros_like(k_vel))


def example_inputs(bodies: int, batch: int = 2, seed: int = 0) -> tuple[Tensor, ...]:
    """Random body states (unit quaternions) in the order of :data:`INPUTS`, ``[batch, bodies, .]``."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(2):
        pos = torch.randn(batch, bodies, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 0.9])
        vel = torch.randn(batch, bodies, 3, generator=g)
        rot = quat_normalize(torch.randn(batch, bodies, 4, generator=g))
        ang = torch.randn(batch, bodies, 3, generator=g) * 2.0
        out += [pos, vel, rot, ang]
    return tuple(out)
