"""``supertrack bench train-step``: how fast a preset's two training steps and the gym run here.

For the GPU machine (issue 16) and any other: the trainer of ``preset`` (``paper`` by default:
Table 1's 5 x 1024 networks and batches) on the networks' device (CUDA when there is one), its
buffer filled by the gym with plain PD, then ``steps`` world-model steps and ``steps`` policy
steps timed after ``warmup`` of each (the first ones compile, and are reported apart); and the
gym alone with every core (``threads`` shards, the preset's characters) for ``gym_seconds``.
With no ``data`` it tracks a synthetic DeepMimic motion written to a temporary folder, so it runs
on a machine with no motion data and no network; the timings do not depend on the motion.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import torch

from supertrack.bench.machine import machine_info
from supertrack.character.reference import build_reference
from supertrack.character.registry import get_character
from supertrack.learn.config import apply_overrides, fresh
from supertrack.learn.trainer import Trainer
from supertrack.mocap.database import load_database
from supertrack.mocap.synthetic import write_synthetic_deepmimic
from supertrack.sim.gym import Gym
from supertrack.sim.step import zero_policy


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time(fn, n: int, device: torch.device) -> float:
    """Seconds per call of ``fn`` over ``n`` calls."""
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    _sync(device)
    return (time.perf_counter() - t0) / n


def bench_train_step(preset: str = "paper", data: str | None = None, steps: int = 20, warmup: int = 3,
                     gym_seconds: float = 20.0, threads: int | None = None, sets: list[str] | None = None,
                     progress=print) -> dict:
    threads = threads or os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp:
        spec = data or str(write_synthetic_deepmimic(Path(tmp) / "motion"))
        db = load_database(spec, progress=lambda m: None)
        character = get_character("auto", db)
        reference = build_reference(db.clips, character, db.weights)
        cfg = apply_overrides(fresh(preset, spec, 0), ["log_every_s=1e9", "checkpoint_every_s=1e9",
                                                       *(sets or [])])
        trainer = Trainer(cfg, character, reference, Path(tmp) / "run", progress=lambda m: None)
        try:
            need = max(cfg.min_buffer_frames, 4 * cfg.policy.window)
            progress(f"  filling the buffer with plain PD ({need} frames, {cfg.gym.characters} characters)")
            while trainer.buffer.size < need or not trainer.buffer.can_sample(cfg.policy.window):
                for ep in trainer.gym.step(steps=16):
                    trainer.buffer.add(ep)
            device = trainer.device
            first = {}
            for name, step in (("world_model", trainer.world_model_step), ("policy", trainer.policy_step)):
                first[name] = _time(step, 1, device)  # compiles, with cfg.compile
                progress(f"  {name}: first step {first[name]:.1f} s (compile included)")
                if warmup > 1:
                    _time(step, warmup - 1, device)
            wm_s = _time(trainer.world_model_step, steps, device)
            pol_s = _time(trainer.policy_step, steps, device)
            progress(f"  world model {1 / wm_s:.2f} steps/s, policy {1 / pol_s:.2f} steps/s on {device}")
        finally:
            trainer.gym.close()
            trainer.log.close()
        gym_cfg = cfg.gym
        gym_cfg.threads = threads
        gym = Gym(character, reference, gym_cfg)
        try:
            gym.step(zero_policy, steps=8)  # compile and warm up
            t0, n = time.perf_counter(), 0
            while time.perf_counter() - t0 < gym_seconds:
                gym.step(zero_policy, steps=8)
                n += 8
            gym_rate = n * gym.num_characters / (time.perf_counter() - t0)
        finally:
            gym.close()
        progress(f"  gym: {gym_rate:,.0f} samples/s with {threads} threads, {gym_cfg.characters} characters")
    wm, pol = cfg.world_model, cfg.policy
    return {
        "benchmark": "train_step", "preset": preset, "data": data or "synthetic DeepMimic motion",
        "device": str(device), "cuda_device": torch.cuda.get_device_name() if device.type == "cuda" else None,
        "world_model": {"net": f"{wm.net.layers} x {wm.net.units}", "batch": wm.batch, "window": wm.window,
                        "first_step_s": round(first["world_model"], 3), "steps_per_s": round(1 / wm_s, 3)},
        "policy": {"net": f"{pol.net.layers} x {pol.net.units}", "batch": pol.batch, "window": pol.window,
                   "first_step_s": round(first["policy"], 3), "steps_per_s": round(1 / pol_s, 3)},
        "iterations_per_s": round(1 / (wm_s + pol_s), 3),  # a world-model step holds its `updates` batches
        "gym": {"threads": threads, "characters": gym_cfg.characters, "samples_per_s": round(gym_rate, 1)},
        "compile": cfg.compile, "compile_scope": cfg.compile_scope, "compile_mode": cfg.compile_mode, "bf16": cfg.bf16,
        "steps": steps,
        **machine_info(torch.get_num_threads()),
    }
