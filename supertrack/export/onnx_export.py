"""``supertrack export``: the whole control path of a trained policy as one ONNX file.

The graph (:mod:`supertrack.export.graph`) takes what an engine has, the world-space rigid-body
states of the simulated character and of the next kinematic target, and returns the PD targets.
This module writes it, checks it against PyTorch, quantises it, and puts beside the ``.onnx`` file
the JSON sidecar and ``reference.npz`` (:mod:`supertrack.export.sidecar`) and ``character.xml``
(the MuJoCo model).

Precisions: ``fp32``; ``int8`` (the MLP's matrix products with int8 weights and dynamically
quantised activations, ``onnxruntime.quantization.quantize_dynamic``; the quaternion maths stays
fp32). ONNX Runtime's CPU provider has no bf16 matrix product, so there is no bf16 variant.
"""

from __future__ import annotations

import json
import logging
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch

from supertrack.character.character import Character
from supertrack.character.kinematics import Kinematics
from supertrack.errors import SupertrackError
from supertrack.export.graph import OPSET, ExportedPolicy, example_inputs, reference_targets
from supertrack.export.runtime import INPUTS, OUTPUTS
from supertrack.export.sidecar import reference_arrays, sidecar
from supertrack.learn.networks import Policy
from supertrack.sim.step import policy_ground, sees_drift
from supertrack.state import BodyState

PRECISIONS = ("fp32", "int8")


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
    """``dst``: ``src`` with the MLP's matrix products in int8 (per-channel weights, dynamic activations).

    Weights use 7 of the 8 bits (``reduce_range``): on x86 CPUs without VNNI (AVX2 ones, the AMD EPYC
    of this project's machines among them) ONNX Runtime's u8 x s8 products otherwise saturate, and
    the int8 test's policy's PD targets were 0.27 off fp32's (largest quaternion component; the test's bound
    is 0.03), and within the bound with 7-bit weights."""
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
            quantize_dynamic(str(mm), str(dst), weight_type=QuantType.QInt8, per_channel=True, reduce_range=True,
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

    from supertrack.sim.shard import reference_lift

    out = Path(out)
    if out.suffix != ".onnx":
        raise SupertrackError(f"--out {out}: give a file name ending in .onnx")
    char, ref, gym = run.character, run.reference, run.config.gym
    if gym.targets != "offset":
        raise SupertrackError(f"{run.path}: export takes policies of offset targets; this run's are "
                              f"gym.targets={gym.targets} (the paper's comparison setting, §6)")
    if policy_ground(gym) is not None:  # rough ground, or gym.drift_on_flat
        drift = " and the roots' drift (§4.2)" if sees_drift(gym) else ""
        seen = (f"the heights of {gym.terrain.kind} ground{drift}" if gym.terrain.kind != "flat"
                else "the roots' drift on flat ground (§4.2, gym.drift_on_flat)")
        raise SupertrackError(f"{run.path}: this run's policy sees {seen}, which the ONNX graph has no inputs for yet")
    out.parent.mkdir(parents=True, exist_ok=True)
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
    lift = reference_lift(model, Kinematics(char), ref)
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
