"""``supertrack export``: the whole control path of a trained policy as one ONNX file.

The graph takes what an engine has, the world-space rigid-body state of the simulated character S
and of the kinematic target K (the reference pose of the *next* control frame), and returns the PD
targets: ``Local(S)``, ``Local(K)``, the normaliser, the MLP, the hinge mask, the kinematic joint
rotations and velocities of K (:func:`~supertrack.character.reference.joint_targets`) and
``t = exp(alpha/2 o) (x) k_t`` are all inside. Beside the ``.onnx`` file go a JSON sidecar (names,
order, units, frames, rates, gains), ``reference.npz`` (the reference motion as plain arrays, for
drivers without PyTorch) and ``character.xml`` (the MuJoCo model).

Precisions: ``fp32``; ``int8`` (the MLP's matrix products with int8 weights and dynamically
quantised activations, ``onnxruntime.quantization.quantize_dynamic``; the quaternion maths stays
fp32). ONNX Runtime's CPU provider has no bf16 matrix product, so there is no bf16 variant.
"""

from __future__ import annotations

import copy
import json
import logging
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from supertrack.character.character import Character
from supertrack.character.kinematics import Kinematics
from supertrack.character.reference import Reference, joint_targets
from supertrack.errors import SupertrackError
from supertrack.export.runtime import INPUTS, OUTPUTS
from supertrack.learn.networks import Policy
from supertrack.math.quat import quat_conj, quat_mul, quat_normalize, quat_to_matrix
from supertrack.math.targets import mask_hinges, pd_targets
from supertrack.state import BodyState

OPSET = 17
PRECISIONS = ("fp32", "int8")
FORMAT = "supertrack-onnx-policy"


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
        offsets = mask_hinges(policy(sim, kin), character.hinge_axes[1:].to(kin.rot), character.hinge_mask)
        target = quat_normalize(pd_targets(offsets, k_rot, policy.alpha))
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


def export_onnx(module: ExportedPolicy, path: str | Path) -> None:
    """Write ``module`` as fp32 ONNX (opset 17, batch axis free) and check that ONNX Runtime runs it."""
    import onnx

    path = Path(path)
    bodies = module.character.num_bodies
    axes = {name: {0: "batch"} for name in INPUTS + OUTPUTS}
    module = module.eval()
    with torch.no_grad(), warnings.catch_warnings():
        # The tracer warns about Python bools taken from constant tensors (the hinge mask): constants, so exact.
        warnings.simplefilter("ignore")
        torch.onnx.export(module, example_inputs(bodies), str(path), input_names=list(INPUTS),
                          output_names=list(OUTPUTS), dynamic_axes=axes, opset_version=OPSET, dynamo=False,
                          do_constant_folding=True)
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    check_runs(path, bodies)


def check_runs(path: str | Path, bodies: int) -> None:
    """Open ``path`` in ONNX Runtime (which refuses ops it cannot run) and run batches of 1 and 3."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # errors only
    try:
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        for n in (1, 3):
            feeds = {k: v.numpy() for k, v in zip(INPUTS, example_inputs(bodies, n, seed=n), strict=True)}
            rot, vel = sess.run(list(OUTPUTS), feeds)
            if rot.shape != (n, bodies - 1, 4) or vel.shape != (n, bodies - 1, 3) or not np.isfinite(rot).all():
                raise SupertrackError(f"{path}: ONNX Runtime gave outputs of shape {rot.shape}, {vel.shape}")
    except SupertrackError:
        raise
    except Exception as e:  # ORT raises its own exception types for unsupported ops
        raise SupertrackError(f"{path}: ONNX Runtime cannot run the exported graph: {e}") from None


def _gemm_to_matmul(model) -> list[str]:
    """Rewrite ``Gemm(A, W, b, transB=1)`` (the MLP's layers) as ``MatMul(A, W^T) + b`` in place, since
    dynamic quantisation only quantises MatMul; returns the new MatMul nodes' names."""
    from onnx import helper, numpy_helper

    inits = {t.name: t for t in model.graph.initializer}
    nodes, names = [], []
    for node in model.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if (node.op_type != "Gemm" or attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0
                or attrs.get("beta", 1.0) != 1.0 or node.input[1] not in inits):
            nodes.append(node)
            continue
        w = numpy_helper.to_array(inits[node.input[1]])
        if attrs.get("transB", 0):
            w = w.T
        wt_name = node.input[1] + "_t"
        model.graph.initializer.remove(inits[node.input[1]])
        model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w), wt_name))
        mm = node.output[0] + "_mm"
        names.append(node.name + "_matmul")
        nodes.append(helper.make_node("MatMul", [node.input[0], wt_name], [mm], name=names[-1]))
        if len(node.input) > 2 and node.input[2]:
            nodes.append(helper.make_node("Add", [mm, node.input[2]], [node.output[0]], name=node.name + "_add"))
        else:
            nodes.append(helper.make_node("Identity", [mm], [node.output[0]], name=node.name + "_id"))
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    return names


def quantize_int8(src: str | Path, dst: str | Path, bodies: int) -> None:
    """``dst``: ``src`` with the MLP's matrix products in int8 (per-channel weights, dynamic activations)."""
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.load(str(src))
    layers = _gemm_to_matmul(model)  # only these: the quaternion maths' small constant products stay fp32
    root = logging.getLogger()
    level = root.level
    with tempfile.TemporaryDirectory() as tmp:
        mm = Path(tmp) / "matmul.onnx"
        onnx.save(model, str(mm))
        root.setLevel(logging.ERROR)  # the quantiser suggests pre-processing, meant for conv nets
        try:
            quantize_dynamic(str(mm), str(dst), weight_type=QuantType.QInt8, per_channel=True,
                             op_types_to_quantize=["MatMul"], nodes_to_quantize=layers)
        finally:
            root.setLevel(level)
    check_runs(dst, bodies)


def write_policy(policy: Policy, character: Character, path: str | Path, precision: str = "fp32",
                 target_velocity: bool = True) -> None:
    """Export ``policy`` for ``character`` to ``path`` in ``precision`` (one of :data:`PRECISIONS`)."""
    if precision not in PRECISIONS:
        raise SupertrackError(f"unknown precision {precision!r}; known: {list(PRECISIONS)} "
                              "(ONNX Runtime's CPU provider has no bf16 matrix product)")
    path = Path(path)
    module = ExportedPolicy(policy, character, target_velocity)
    if precision == "fp32":
        export_onnx(module, path)
        return
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = Path(tmp) / "fp32.onnx"
        export_onnx(module, fp32)
        quantize_int8(fp32, path, character.num_bodies)


# -- the files beside the .onnx ------------------------------------------------------------------
def sidecar(character: Character, policy: Policy, *, precision: str, control_hz: float, physics_hz: float,
            substeps: int, target_velocity: bool, fall_height: float, min_frames: int, onnx_file: str,
            extra: dict | None = None) -> dict:
    """The JSON description of an exported policy: what every input and output is and how to apply it."""
    b, j = character.num_bodies, character.num_joints
    names = character.body_names
    joints = []
    for k in range(j):
        body = k + 1
        hinge = character.joint_dofs[body] == "hinge"
        joints.append({
            "index": k, "name": names[body], "body": body, "parent": names[character.body_parents[body]],
            "type": character.joint_dofs[body],
            "hinge_axis": [round(float(x), 6) for x in character.hinge_axes[body]] if hinge else None,
            "rest_quat": [round(float(x), 6) for x in character.body_quat[body]],
            "kp": float(character.kp[body]), "kd": float(character.kd[body]),
        })
    state = [("pos", [b, 3], "m", "body origin position, world frame"),
             ("vel", [b, 3], "m/s", "linear velocity of the body origin, world frame"),
             ("rot", [b, 4], "1", "body rotation in the world, unit quaternion w-x-y-z"),
             ("ang", [b, 3], "rad/s", "angular velocity, world frame")]
    inputs = [{"name": f"{who}_{f}", "shape": ["batch", *shape], "dtype": "float32", "unit": unit,
               "meaning": f"{label}: {text}"}
              for who, label in (("sim", "simulated character S_t"),
                                 ("kin", "kinematic target K_t+1 (the reference pose of the next control frame)"))
              for f, shape, unit, text in state]
    outputs = [
        {"name": "target_rot", "shape": ["batch", j, 4], "dtype": "float32", "unit": "1",
         "meaning": "PD target rotation of each joint: the child body's rotation in its parent body's frame, "
                    "unit quaternion w-x-y-z (includes the rest rotation rest_quat; MuJoCo ball qpos = "
                    "conj(rest_quat) (x) target_rot; hinge angle = the rotation about hinge_axis)"},
        {"name": "target_vel", "shape": ["batch", j, 3], "dtype": "float32", "unit": "rad/s",
         "meaning": "PD target rotational velocity of each joint: the child's angular velocity relative to its "
                    "parent, in the child body's frame" + ("" if target_velocity else " (zero: trained without)")},
    ]
    return {
        "format": FORMAT, "version": 1, "onnx": onnx_file, "precision": precision, "opset": OPSET,
        "character": character.name, "bodies": list(names), "body_parents": list(character.body_parents),
        "joints": joints, "joint_names": [names[k + 1] for k in range(j)],
        "head_body": character.head, "head_body_name": names[character.head],
        "inputs": inputs, "outputs": outputs,
        "units": {"length": "m", "linear_velocity": "m/s", "angular_velocity": "rad/s", "angle": "rad",
                  "kp": "N m/rad", "kd": "N m s/rad", "time": "s"},
        "frames": {"world": "right-handed, Z up, gravity -Z, ground plane z = 0",
                   "quaternion": "w, x, y, z; rotates vectors actively (v' = q v q^-1)",
                   "target_rot": "joint j (body j+1) relative to its parent body's frame",
                   "target_vel": "child body frame"},
        "control_rate_hz": control_hz, "physics_rate_hz": physics_hz, "substeps": substeps,
        "alpha_rad": float(policy.alpha), "target_velocity": target_velocity,
        "pd": "per joint: torque = kp * (target_rot - q) + kd * (target_vel - qdot), held for the substeps "
              "of one control step (MuJoCo: qpos_spring = target, stiffness kp, damping kd, "
              "qfrc_applied = kd * target_vel)",
        "fall_rule": {"head_body": character.head, "height_m": fall_height, "after_frames": min_frames},
        **(extra or {}),
    }


def reference_arrays(character: Character, reference: Reference, lift: Tensor) -> dict[str, np.ndarray]:
    """The reference as plain arrays for drivers without PyTorch (``reference.npz``).

    ``state [F, B, 13]`` (pos, vel, rot w-x-y-z, ang; world, no loop shift), ``qpos [F, nq]`` /
    ``qvel [F, nv]`` (MuJoCo coordinates of each frame, before ``lift``), ``lift [F]`` (m to add to the
    root height at a reset), ``clip_start``/``clip_len [C]`` (frames; for a cyclic clip the cycle),
    ``cyclic [C]``, ``carry [C, 3]`` (root travel per cycle), ``weights [C]``, ``names [C]``, ``fps``.
    """
    kin = Kinematics(character)
    qpos, qvel = kin.joint_coordinates(reference.state[:, 0].map(torch.Tensor.double),
                                       reference.joint_rot.double(), reference.joint_vel.double())
    return {
        "state": reference.state.flat().numpy().astype(np.float32),
        "qpos": qpos.numpy(), "qvel": qvel.numpy(), "lift": lift.numpy().astype(np.float32),
        "clip_start": reference.clip_start.numpy().astype(np.int64),
        "clip_len": reference.clip_len.numpy().astype(np.int64),
        "cyclic": reference.cyclic.numpy().astype(bool), "carry": reference.carry.numpy().astype(np.float32),
        "weights": reference.weights.numpy().astype(np.float64), "names": np.array(reference.names),
        "fps": np.array(reference.fps, dtype=np.float64),
    }


def parity(policy: Policy, character: Character, path: str | Path, sim: BodyState, kin: BodyState,
           target_velocity: bool = True) -> dict[str, float]:
    """Largest differences between ONNX Runtime on ``path`` and the PyTorch path
    (:func:`reference_targets`) on states ``[N, B]``: quaternion components (sign-aligned) and rad/s."""
    from supertrack.export.runtime import OnnxPolicy

    with torch.no_grad():
        want_rot, want_vel = reference_targets(policy, character, sim, kin, target_velocity)
    arrays = [t.float().numpy() for t in (sim.pos, sim.vel, sim.rot, sim.ang, kin.pos, kin.vel, kin.rot, kin.ang)]
    rot, vel = (torch.from_numpy(a) for a in OnnxPolicy(path)(*arrays))
    rot_err = torch.minimum((rot - want_rot).abs().amax(-1), (rot + want_rot).abs().amax(-1))
    return {"target_rot": float(rot_err.max()), "target_vel": float((vel - want_vel).abs().max())}


def export_run(run, out: str | Path, precision: str = "fp32", check_frames: int = 256) -> dict:
    """Write ``out`` (.onnx), its ``.json`` sidecar, ``reference.npz`` and ``character.xml`` for a
    :class:`~supertrack.eval.run.Run`; returns the sidecar. The export is checked against PyTorch on
    ``check_frames`` reference frames (S = frame i, K = frame i + 1) and on random states; an fp32
    file that differs by more than 1e-4 is an error."""
    import mujoco

    from supertrack.sim.gym import _reference_lift

    out = Path(out)
    if out.suffix != ".onnx":
        raise SupertrackError(f"--out {out}: give a file name ending in .onnx")
    out.parent.mkdir(parents=True, exist_ok=True)
    char, ref, gym = run.character, run.reference, run.config.gym
    policy = run.models.policy.cpu().eval()
    write_policy(policy, char, out, precision, gym.target_velocity)
    idx = torch.linspace(0, ref.num_frames - 2, min(check_frames, ref.num_frames - 1)).long()
    random = [BodyState(*example_inputs(char.num_bodies, 64, seed=7)[k:k + 4]) for k in (0, 4)]
    check = {"reference_frames": parity(policy, char, out, ref.state[idx], ref.state[idx + 1], gym.target_velocity),
             "random_states": parity(policy, char, out, *random, gym.target_velocity)}
    worst = max(check["reference_frames"]["target_rot"], check["reference_frames"]["target_vel"])
    if precision == "fp32" and worst > 1e-4:
        raise SupertrackError(f"{out}: ONNX Runtime and PyTorch differ by {worst:.2e} on reference states")
    model = mujoco.MjModel.from_xml_string(char.mjcf)
    lift = _reference_lift(model, Kinematics(char), ref)
    np.savez(out.parent / "reference.npz", **reference_arrays(char, ref, lift))
    (out.parent / "character.xml").write_text(char.mjcf)
    meta = sidecar(char, policy, precision=precision, control_hz=float(ref.fps),
                   physics_hz=float(ref.fps) * gym.substeps, substeps=gym.substeps,
                   target_velocity=gym.target_velocity, fall_height=gym.fall_height, min_frames=gym.min_frames,
                   onnx_file=out.name,
                   extra={"reference": "reference.npz", "mjcf": "character.xml", "run": str(Path(run.path).resolve()),
                          "iteration": run.iteration, "data": list(run.config.data), "clips": list(ref.names),
                          "network": {"layers": run.config.policy.net.layers, "units": run.config.policy.net.units},
                          "timestep_s": float(model.opt.timestep), "parity_vs_pytorch": check})
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta
