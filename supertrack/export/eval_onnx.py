"""``supertrack eval-onnx``: an exported policy through :func:`~supertrack.eval.evaluate.evaluate`, so
that its figures compare with ``supertrack eval`` of the run it came from on the same footing (same
gym, same starts for the same seed)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from supertrack.character.character import Character
from supertrack.character.reference import joint_targets
from supertrack.errors import SupertrackError
from supertrack.export.runtime import OnnxPolicy, load_sidecar
from supertrack.math.quat import quat_conj, quat_mul, quat_to_rotvec
from supertrack.state import BodyState


class OnnxOffsets:
    """A gym policy (``(S [N, B], K_next [N, B]) -> offsets [N, J, 3]``) that runs the ONNX file.

    The file returns PD targets ``t``; the gym builds ``exp(alpha/2 o) (x) k`` itself, so the
    offsets handed back are ``o = rotvec(t (x) k^-1) / alpha`` with ``k`` the kinematic joint
    rotations of ``K_next``: the gym then applies the file's own targets (to float rounding).
    """

    def __init__(self, policy: OnnxPolicy, character: Character, alpha: float):
        self.policy = policy
        self.character = character
        self.alpha = alpha

    def __call__(self, sim: BodyState, kin_next: BodyState) -> Tensor:
        arrays = [t.float().numpy() for t in (sim.pos, sim.vel, sim.rot, sim.ang,
                                              kin_next.pos, kin_next.vel, kin_next.rot, kin_next.ang)]
        target_rot, _ = self.policy(*arrays)
        k_rot, _ = joint_targets(self.character, kin_next)
        delta = quat_mul(torch.from_numpy(target_rot).to(k_rot), quat_conj(k_rot))
        return quat_to_rotvec(delta) / self.alpha


def evaluate_onnx(path: str | Path, run_path: str | Path | None = None, episodes: int = 64,
                  max_seconds: float = 60.0, seed: int = 0, threads: int = 1, progress=None) -> dict:
    """Evaluate the exported ``path`` on the character, reference and gym settings of its run
    (``run_path``, default the run named in the sidecar)."""
    from supertrack.eval.evaluate import EvalConfig, evaluate
    from supertrack.eval.run import open_run

    path = Path(path)
    if not path.exists():
        raise SupertrackError(f"{path}: no such file")
    try:
        meta = load_sidecar(path)
    except FileNotFoundError as e:
        raise SupertrackError(str(e)) from None
    run_path = run_path or meta.get("run")
    if run_path is None:
        raise SupertrackError(f"{path}: the sidecar names no run folder; pass --run")
    run = open_run(run_path)
    if run.character.body_names != meta["bodies"]:
        raise SupertrackError(f"{path}: its bodies differ from those of the character of {run_path}")
    policy = OnnxOffsets(OnnxPolicy(path, threads), run.character, float(meta["alpha_rad"]))
    result = evaluate(run.character, run.reference, policy, run.config.gym,
                      EvalConfig(episodes, max_seconds, seed), progress=progress)
    return {"policy": str(path), "precision": meta.get("precision"), "run": str(run_path),
            "clips": run.reference.names, **result}
