"""Run an exported policy with ONNX Runtime alone: numpy in, numpy out, no PyTorch.

This module imports only numpy at import time (onnxruntime when a policy is opened), so that it
works where torch is not installed. See ``examples/track_with_onnx.py`` for a whole MuJoCo driver.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

INPUTS = ("sim_pos", "sim_vel", "sim_rot", "sim_ang", "kin_pos", "kin_vel", "kin_rot", "kin_ang")
OUTPUTS = ("target_rot", "target_vel")


def load_sidecar(path: str | Path) -> dict:
    """The JSON sidecar of ``path`` (``policy.onnx`` -> ``policy.json``)."""
    path = Path(path)
    side = path.with_suffix(".json")
    if not side.exists():
        raise FileNotFoundError(f"{side}: no sidecar beside {path.name} (write both with `supertrack export`)")
    return json.loads(side.read_text())


class OnnxPolicy:
    """An exported policy in an ONNX Runtime session on the CPU.

    ``policy(sim_pos [N, B, 3], sim_vel, sim_rot [N, B, 4], sim_ang, kin_pos, kin_vel, kin_rot, kin_ang)
    -> (target_rot [N, J, 4], target_vel [N, J, 3])``, float32 numpy, world frame, w-x-y-z; ``kin_*``
    is the kinematic target of the next control frame. ``threads``: ONNX Runtime intra-op threads.
    """

    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # no warnings about initializers the optimiser folded away
        self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        names = [i.name for i in self.session.get_inputs()]
        if tuple(names) != INPUTS:
            raise ValueError(f"{path}: inputs {names}, expected {list(INPUTS)}")
        self.bodies = int(self.session.get_inputs()[0].shape[1])
        self.joints = self.bodies - 1
        side = self.path.with_suffix(".json")
        self.meta: dict | None = json.loads(side.read_text()) if side.exists() else None

    def __call__(self, sim_pos, sim_vel, sim_rot, sim_ang, kin_pos, kin_vel, kin_rot, kin_ang
                 ) -> tuple[np.ndarray, np.ndarray]:
        arrays = (sim_pos, sim_vel, sim_rot, sim_ang, kin_pos, kin_vel, kin_rot, kin_ang)
        feeds = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in zip(INPUTS, arrays, strict=True)}
        rot, vel = self.session.run(list(OUTPUTS), feeds)
        return rot, vel

    def from_states(self, sim: np.ndarray, kin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same from packed states ``[N, B, 13]`` (pos, vel, rot, ang), as in ``reference.npz``."""
        return self(sim[..., 0:3], sim[..., 3:6], sim[..., 6:10], sim[..., 10:13],
                    kin[..., 0:3], kin[..., 3:6], kin[..., 6:10], kin[..., 10:13])

    def bound(self, batch: int) -> BoundPolicy:
        """A :class:`BoundPolicy` for ``batch`` characters (buffers allocated once)."""
        return BoundPolicy(self, batch)


class BoundPolicy:
    """An :class:`OnnxPolicy` with its inputs and outputs bound to fixed numpy buffers (ONNX Runtime's
    I/O binding): write the state into ``inputs[name]``, call :meth:`run`, read ``target_rot`` and
    ``target_vel``. No allocation or conversion per call, which is how an engine would call it."""

    def __init__(self, policy: OnnxPolicy, batch: int):
        import onnxruntime as ort

        b, j = policy.bodies, policy.joints
        widths = {"pos": 3, "vel": 3, "rot": 4, "ang": 3}
        self.inputs = {k: np.zeros((batch, b, widths[k.split("_")[1]]), np.float32) for k in INPUTS}
        for k in ("sim_rot", "kin_rot"):
            self.inputs[k][..., 0] = 1.0
        self.target_rot = np.zeros((batch, j, 4), np.float32)
        self.target_vel = np.zeros((batch, j, 3), np.float32)
        self.session = policy.session
        self.binding = self.session.io_binding()
        for k, v in self.inputs.items():
            self.binding.bind_ortvalue_input(k, ort.OrtValue.ortvalue_from_numpy(v))
        for k, v in (("target_rot", self.target_rot), ("target_vel", self.target_vel)):
            self.binding.bind_ortvalue_output(k, ort.OrtValue.ortvalue_from_numpy(v))

    def run(self) -> None:
        self.session.run_with_iobinding(self.binding)
