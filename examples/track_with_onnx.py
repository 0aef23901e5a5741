"""Drive the MuJoCo character with an exported SuperTrack policy: ONNX Runtime, MuJoCo and numpy only.

    supertrack export runs/walk --out export/policy.onnx
    python examples/track_with_onnx.py export/policy.onnx --episodes 32 --max-seconds 10

This is the loop an engine runs, written out: read the ragdoll's rigid-body state, look up the
kinematic target of the next frame, ask the policy for PD targets, hold them for 4 physics steps.
It reads only the files ``supertrack export`` writes beside the ``.onnx``: the JSON sidecar, the
MuJoCo model (``character.xml``) and the reference motion (``reference.npz``); PyTorch is never
imported. Every episode starts at a random reference frame; a fall (head height off the reference
by more than 0.25 m, after 48 frames) ends it; a non-cyclic clip that ends is restarted at a new
random frame with the clock running on (METHOD.md §5, as ``supertrack eval``). Prints survival and
episode length as a JSON object on the last line.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import mujoco
import numpy as np
import onnxruntime as ort

SURVIVAL_TIMES_S = (5, 10, 30, 60)
EPISODE_FRAMES = 512


# -- files -------------------------------------------------------------------------------------
def load_export(onnx_path: str | Path) -> tuple[dict, dict, mujoco.MjModel]:
    """The sidecar, the reference arrays and the MuJoCo model written beside ``onnx_path``."""
    onnx_path = Path(onnx_path)
    meta = json.loads(onnx_path.with_suffix(".json").read_text())
    with np.load(onnx_path.parent / meta["reference"]) as f:
        ref = {k: f[k] for k in f.files}
    model = mujoco.MjModel.from_xml_path(str(onnx_path.parent / meta["mjcf"]))
    return meta, ref, model


def open_session(onnx_path: str | Path, threads: int = 1) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(onnx_path), opts, providers=["CPUExecutionProvider"])


# -- the reference -----------------------------------------------------------------------------
def frame_index(ref: dict, clip: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row of frame ``t`` of ``clip`` in the reference arrays and the root shift from looping a
    cyclic clip. ``[N] -> [N], [N, 3]``."""
    length = ref["clip_len"][clip]
    cyc = ref["cyclic"][clip]
    cycles = np.where(cyc, t // length, 0)
    local = np.where(cyc, t - cycles * length, np.minimum(t, length - 1))
    return ref["clip_start"][clip] + local, cycles[:, None] * ref["carry"][clip]


def kinematic_state(ref: dict, clip: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Reference body states ``[N, B, 13]`` (pos, vel, rot w-x-y-z, ang; world) at ``(clip, t)``."""
    row, shift = frame_index(ref, clip, t)
    state = ref["state"][row].copy()
    state[:, :, 0:3] += shift[:, None, :].astype(np.float32)
    return state


def sample_starts(ref: dict, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Random ``(clip, frame)`` starts: clips by weight, frames uniform (not a non-cyclic clip's last)."""
    w = ref["weights"] / ref["weights"].sum()
    clip = rng.choice(len(w), size=count, p=w)
    length = ref["clip_len"][clip]
    last = np.where(ref["cyclic"][clip], length, np.maximum(length - 1, 1))
    return clip, (rng.random(count) * last).astype(np.int64)


# -- MuJoCo: reading the rigid-body state and applying PD targets -------------------------------
class Character:
    """The MuJoCo side of one exported character: body ids, joint addresses, gains."""

    def __init__(self, model: mujoco.MjModel, meta: dict):
        self.model = model
        self.body_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in meta["bodies"]])
        if (self.body_ids < 0).any():
            raise ValueError("the MJCF lacks bodies named in the sidecar")
        self.root_ids = model.body_rootid[self.body_ids]
        self.joints = meta["joints"]
        self.qpos_adr, self.dof_adr = [], []
        for j in self.joints:
            jnt = model.body_jntadr[self.body_ids[j["body"]]]
            self.qpos_adr.append(int(model.jnt_qposadr[jnt]))
            self.dof_adr.append(int(model.jnt_dofadr[jnt]))
        self.rest_conj = np.array([quat_conj(np.array(j["rest_quat"])) for j in self.joints])  # [J, 4]
        self.rest_identity = bool(np.allclose(self.rest_conj, [1.0, 0.0, 0.0, 0.0]))
        self.dof_kd = np.asarray(model.dof_damping).copy()
        self.head = int(meta["head_body"])

    def read_state(self, data: mujoco.MjData) -> np.ndarray:
        """Body states ``[B, 13]`` from MuJoCo: body origin positions, rotations (w-x-y-z), world
        angular velocities and the linear velocities of the body origins (``cvel`` is given at the
        subtree centre of mass: shift it to the origin, ``v_o = v_c + w x (x_o - x_c)``)."""
        m = self.model
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        mujoco.mj_comVel(m, data)
        ids = self.body_ids
        pos = data.xpos[ids]
        cvel = data.cvel[ids]  # [B, 6]: angular, then linear at subtree_com of the root
        ang = cvel[:, 0:3]
        vel = cvel[:, 3:6] + np.cross(ang, pos - data.subtree_com[self.root_ids])
        return np.concatenate((pos, vel, data.xquat[ids], ang), axis=1)

    def apply_targets(self, model: mujoco.MjModel, data: mujoco.MjData, target_rot: np.ndarray,
                      target_vel: np.ndarray) -> None:
        """PD targets of one character (``[J, 4]``, ``[J, 3]``) into MuJoCo: joint spring rest positions
        ``qpos_spring`` (stiffness kp, damping kd in the model) and ``qfrc_applied = kd * target_vel``."""
        rot = target_rot if self.rest_identity else quat_mul(self.rest_conj, target_rot)
        data.qfrc_applied[:] = 0.0
        for k, j in enumerate(self.joints):
            q, d = self.qpos_adr[k], self.dof_adr[k]
            if j["type"] == "hinge":
                axis = np.array(j["hinge_axis"])
                model.qpos_spring[q] = float(quat_to_rotvec(rot[k]) @ axis)
                data.qfrc_applied[d] = self.dof_kd[d] * float(target_vel[k] @ axis)
            else:
                model.qpos_spring[q:q + 4] = rot[k]
                data.qfrc_applied[d:d + 3] = self.dof_kd[d:d + 3] * target_vel[k]


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a (x) b``, ``[..., 4]`` w-x-y-z."""
    aw, av, bw, bv = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
    w = aw * bw - (av * bv).sum(-1, keepdims=True)
    return np.concatenate((w, aw * bv + bw * av + np.cross(av, bv)), -1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis times angle, shortest arc) of one quaternion."""
    q = -q if q[0] < 0 else q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-9:
        return 2.0 * q[1:]
    return (2.0 * np.arctan2(s, q[0]) / s) * q[1:]


def reset(char: Character, data: mujoco.MjData, ref: dict, clip: int, frame: int) -> None:
    """Put a character in the reference pose of ``(clip, frame)``, lifted clear of the floor."""
    row = int(ref["clip_start"][clip] + frame)
    mujoco.mj_resetData(char.model, data)
    data.qpos[:] = ref["qpos"][row]
    data.qpos[2] += float(ref["lift"][row])
    data.qvel[:] = ref["qvel"][row]


# -- the episodes ------------------------------------------------------------------------------
def track(onnx_path: str | Path, episodes: int = 32, max_seconds: float = 10.0, seed: int = 0,
          threads: int = 1) -> dict:
    """Run ``episodes`` characters together under the ONNX policy; survival and episode length."""
    meta, ref, base = load_export(onnx_path)
    session = open_session(onnx_path, threads)
    char = Character(base, meta)
    models = [copy.copy(base) for _ in range(episodes)]  # qpos_spring is per character
    datas = [mujoco.MjData(m) for m in models]
    rng = np.random.default_rng(seed)
    clip, t = sample_starts(ref, rng, episodes)
    for i in range(episodes):
        reset(char, datas[i], ref, int(clip[i]), int(t[i]))
    fps, substeps = float(meta["control_rate_hz"]), int(meta["substeps"])
    rule = meta["fall_rule"]
    frames = int(round(max_seconds * fps))
    alive = np.ones(episodes, bool)
    age = np.zeros(episodes, np.int64)
    curve = []
    sim = np.stack([char.read_state(d) for d in datas]).astype(np.float32)
    t0 = time.perf_counter()
    for _ in range(frames):
        kin = kinematic_state(ref, clip, t + 1)  # K_{t+1}
        idx = np.nonzero(alive)[0]
        feeds = {f"{who}_{name}": np.ascontiguousarray(x[idx][..., sl])
                 for who, x in (("sim", sim), ("kin", kin))
                 for name, sl in (("pos", slice(0, 3)), ("vel", slice(3, 6)), ("rot", slice(6, 10)),
                                  ("ang", slice(10, 13)))}
        target_rot, target_vel = session.run(["target_rot", "target_vel"], feeds)
        for k, i in enumerate(idx):
            char.apply_targets(models[i], datas[i], target_rot[k].astype(np.float64), target_vel[k])
            for _ in range(substeps):
                mujoco.mj_step(models[i], datas[i])
            sim[i] = char.read_state(datas[i])
        t += 1
        age += alive
        head = char.head
        fell = (np.abs(sim[:, head, 2] - kin[:, head, 2]) > rule["height_m"]) & (age >= rule["after_frames"])
        fell |= ~np.isfinite(sim).all(axis=(1, 2))
        alive &= ~fell
        curve.append(float(alive.mean()))
        ended = alive & ~ref["cyclic"][clip] & (t >= ref["clip_len"][clip] - 1)
        for i in np.nonzero(ended)[0]:
            c, f = sample_starts(ref, rng, 1)
            clip[i], t[i] = c[0], f[0]
            reset(char, datas[i], ref, int(c[0]), int(f[0]))
            sim[i] = char.read_state(datas[i])
        if not alive.any():
            curve += [0.0] * (frames - len(curve))
            break
    lengths = np.minimum(age, EPISODE_FRAMES) / EPISODE_FRAMES
    ci = float(1.96 * lengths.std(ddof=1) / np.sqrt(episodes)) if episodes > 1 else float("nan")
    return {
        "policy": str(onnx_path), "precision": meta["precision"], "episodes": episodes, "seed": seed,
        "max_seconds": max_seconds,
        "survival": {f"{s}s": curve[int(s * fps) - 1] for s in SURVIVAL_TIMES_S if int(s * fps) <= len(curve)},
        "normalized_episode_length": round(float(lengths.mean()), 4),
        "normalized_episode_length_ci95": round(ci, 4),
        "mean_survival_s": round(float(age.mean()) / fps, 2),
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy", help="policy .onnx written by `supertrack export` (its .json, character.xml and "
                                  "reference.npz beside it)")
    p.add_argument("--episodes", type=int, default=32, help="characters simulated together (default 32)")
    p.add_argument("--max-seconds", type=float, default=10.0, help="survival horizon (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random starts")
    p.add_argument("--threads", type=int, default=1, help="ONNX Runtime threads (default 1)")
    args = p.parse_args()
    result = track(args.policy, args.episodes, args.max_seconds, args.seed, args.threads)
    s = result["survival"]
    print(f"normalised episode length {result['normalized_episode_length']:.3f} "
          f"(+-{result['normalized_episode_length_ci95']:.3f}); survival "
          + ", ".join(f"{k} {v:.2f}" for k, v in s.items()) + f"; {result['wall_s']:.1f} s wall")
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
