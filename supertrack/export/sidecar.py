"""The files beside an exported ``.onnx``: the JSON sidecar (names, order, units, frames, rates,
gains: what every input and output is and how to apply it) and ``reference.npz`` (the reference
motion as plain arrays, for drivers without PyTorch)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from supertrack.character.character import Character
from supertrack.character.kinematics import Kinematics
from supertrack.character.reference import Reference
from supertrack.export.graph import OPSET
from supertrack.learn.networks import Policy

FORMAT = "supertrack-onnx-policy"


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
