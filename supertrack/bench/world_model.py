"""``supertrack bench world-model``: open-loop accuracy of a trained world model on fresh episodes.

A new gym (another seed) runs the run's policy with its training noise; from the true state at the
start of each 32-frame window of those episodes (never in the training buffer) the world model is
rolled forward with the recorded PD targets. Reported: mean body position error after 8 and 32
frames, the same for extrapolating every body at its starting velocity, and their ratios.
"""

from __future__ import annotations

import torch

from supertrack.bench.machine import machine_info
from supertrack.eval.run import Run
from supertrack.learn.buffer import Buffer
from supertrack.learn.collector import Collector
from supertrack.sim.gym import Gym
from supertrack.sim.step import GymConfig

HORIZONS = (8, 32)


def bench_world_model(run: Run, windows: int = 512, seed: int = 12345, progress=print) -> dict:
    cfg = run.config
    world_model = run.world_model()
    gym = Gym(run.character, run.reference, GymConfig(**{**cfg.gym.__dict__, "seed": seed, "compile": False}))
    collector = Collector(gym, run.models.policy, cfg.policy.sigma, seed=seed)
    buffer = Buffer(100_000, run.character.num_bodies, run.character.num_joints, seed=seed)
    horizon = max(HORIZONS)
    with torch.no_grad():
        while not buffer.can_sample(horizon + 1) or buffer.size < 20 * (horizon + 1):
            for ep in gym.step(collector.act, steps=8):
                if ep.length > horizon and bool(torch.isfinite(ep.sim.pos).all()):
                    buffer.add(ep)
        gym.close()
        progress(f"  {buffer.episodes_added} fresh episodes, {buffer.size} frames")
        win = buffer.sample(windows, horizon + 1)
        x = win.sim[:, 0]
        dt = 1.0 / run.reference.fps
        errs, const = {}, {}
        for i in range(horizon):
            x = world_model.step(x, win.target_rot[:, i], win.target_vel[:, i], dt)
            k = i + 1
            if k in HORIZONS:
                true = win.sim[:, k]
                errs[k] = float((x.pos - true.pos).norm(dim=-1).mean())
                guess = win.sim.pos[:, 0] + k * dt * win.sim.vel[:, 0]
                const[k] = float((guess - true.pos).norm(dim=-1).mean())
    out = {"benchmark": "world_model", "run": str(run.path), "iteration": run.iteration, "windows": windows}
    for k in HORIZONS:
        out[f"pos_err_m_{k}"] = round(errs[k], 4)
        out[f"const_vel_pos_err_m_{k}"] = round(const[k], 4)
        out[f"ratio_{k}"] = round(errs[k] / max(const[k], 1e-9), 3)
    return {**out, **machine_info(torch.get_num_threads())}
