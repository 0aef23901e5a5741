"""A synthetic DeepMimic motion on the embedded humanoid3d character: for tests of the hinge paths on
a bare clone, and for benchmarks on a machine with no motion data and no network (the GPU machine)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from supertrack.mocap.deepmimic_data import CHARACTER_FILE
from supertrack.mocap.humanoid3d import write_character


def write_synthetic_deepmimic(folder: Path, frames: int = 90) -> Path:
    """A DeepMimic motion file (``humanoid3d_synthetic.txt``, 30 Hz, Y up) beside the embedded
    humanoid3d character file in ``folder``: the knees and elbows (DeepMimic's revolute joints) bend,
    the hips swing, the root moves forward, one cycle a second. Returns the motion file's path."""

    def about(axis: int, angle: float) -> list[float]:
        q = [math.cos(angle / 2), 0.0, 0.0, 0.0]
        q[1 + axis] = math.sin(angle / 2)
        return q

    dt, rows = 1 / 30, []
    for i in range(frames):
        phase = 2 * math.pi * i * dt  # one cycle a second
        legs, arms = [], []
        for sign in (1.0, -1.0):  # right, then left
            swing = 0.4 * sign * math.sin(phase)
            legs.append(about(2, swing) + [-0.3 * (1 - math.cos(phase + sign))] + about(2, -0.2 * swing))
            arms.append(about(2, -swing) + [0.4 + 0.2 * math.sin(phase)])
        rows.append([dt, 0.0, 0.85, 0.6 * i * dt, 1.0, 0.0, 0.0, 0.0]  # root position, rotation
                    + about(0, 0.05 * math.sin(2 * phase)) + about(0, 0.0)  # chest, neck
                    + legs[0] + arms[0] + legs[1] + arms[1])  # right hip/knee/ankle, shoulder/elbow; left
    folder.mkdir(parents=True, exist_ok=True)
    write_character(folder / CHARACTER_FILE)
    path = folder / "humanoid3d_synthetic.txt"
    path.write_text(json.dumps({"Loop": "none", "Frames": rows}))
    return path
