"""``supertrack bench gym``: gym throughput against MuJoCo's own stepping, measured in one run.

The gym runs the zero policy for the given time, buffer writes included (written in the gym's
threads as episodes end, through ``Gym.step(on_episode=...)``); ``shard_ms_per_step`` says where a
shard's step went (its Python, MuJoCo, waiting for its turn, idle at the end of a ``Gym.step``
while the other shard finishes). The baseline steps the very same
models from the gym's current states with ``mujoco.rollout`` on a thread pool of the same size, 45
control steps (180 physics steps) per call, no Python in between, springs and forces held. Gym and
baseline chunks alternate so that both see the same machine load; the ratio is gym / baseline.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np
import torch
from mujoco import rollout

from supertrack.bench.machine import machine_info
from supertrack.learn.buffer import Buffer
from supertrack.sim.gym import Gym
from supertrack.sim.shard import Episode, ShardClock, run_physics
from supertrack.sim.step import zero_policy

GYM_CHUNK = 90  # control steps of the gym between baseline chunks
RAW_CHUNK = 45  # control steps of the baseline per chunk


class RawPhysics:
    """The gym's models stepped by ``mujoco.rollout`` on its own thread pool, no Python per step."""

    def __init__(self, gym: Gym):
        self.gym = gym
        self.threads = gym.cfg.threads
        self.models = [m for s in gym.shards for m in s.models]
        self.datas = [mujoco.MjData(gym.shards[0].model) for _ in range(self.threads)]
        self.pool = rollout.Rollout(nthread=self.threads) if self.threads > 1 else None

    def chunk(self, control_steps: int) -> tuple[int, float]:
        """Step every character ``control_steps`` control steps from the gym's states in one call."""
        shards = self.gym.shards
        steps = control_steps * self.gym.cfg.substeps
        state = np.concatenate([s.state for s in shards])
        control = np.ascontiguousarray(np.repeat(np.concatenate([s._control[:, :1] for s in shards]), steps, 1))
        out = np.zeros((len(self.models), steps, state.shape[1]))
        sensor = np.zeros((len(self.models), steps, 0))
        t0 = time.perf_counter()
        run_physics(self.pool, self.models, self.datas, state, control, out, sensor, self.threads)
        return len(self.models) * control_steps, time.perf_counter() - t0


def bench_gym(gym: Gym, seconds: float, buffer_frames: int = 150_000, progress=print) -> dict:
    """Measure the gym and the raw-physics baseline; returns the JSON-ready figures."""
    buffer = Buffer(buffer_frames, gym.character.num_bodies, gym.character.num_joints)
    raw = RawPhysics(gym)
    gym.step(zero_policy, steps=10)  # warm-up
    for shard in gym.shards:
        shard.clock = ShardClock()
    gym_samples, gym_time, raw_samples, raw_time = 0, 0.0, 0, 0.0
    lengths: list[int] = []

    def keep(episode: Episode) -> None:  # in the gym's threads, one at a time
        buffer.add(episode)
        lengths.append(episode.length - 1)

    n = gym.num_characters
    start = time.perf_counter()
    last_print = start
    while time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        gym.step(zero_policy, steps=GYM_CHUNK, on_episode=keep)
        gym_time += time.perf_counter() - t0
        gym_samples += GYM_CHUNK * n
        s, t = raw.chunk(RAW_CHUNK)
        raw_samples += s
        raw_time += t
        if time.perf_counter() - last_print > 5.0:
            progress(f"  {time.perf_counter() - start:5.1f} s: gym {gym_samples / gym_time:,.0f} samples/s, "
                     f"raw {raw_samples / raw_time:,.0f} samples/s")
            last_print = time.perf_counter()
    gym_rate = gym_samples / gym_time
    raw_rate = raw_samples / raw_time
    max_len = gym.cfg.max_frames or 512
    lengths_t = torch.tensor(lengths, dtype=torch.float32)
    return {
        "benchmark": "gym",
        "character": gym.character.name,
        "clips": gym.ref.names,
        "characters": n,
        "samples_per_s": round(gym_rate, 1),
        "raw_physics_samples_per_s": round(raw_rate, 1),
        "ratio": round(gym_rate / raw_rate, 3),
        "normalized_episode_length": round(float(lengths_t.mean()) / max_len, 4) if lengths else None,
        "episodes": len(lengths),
        "buffer_frames": buffer.size,
        "seconds": round(gym_time + raw_time, 1),
        "shard_ms_per_step": _shard_times(gym, gym_time),
        **machine_info(gym.cfg.threads),
    }


def _shard_times(gym: Gym, gym_time: float) -> dict:
    """A shard's step on average, in ms: its Python, its physics, its waits for a turn, and the time
    its thread sat idle while ``Gym.step`` waited for the other shards to finish their steps (its
    core then helps with the last shard's physics)."""
    clocks = [s.clock for s in gym.shards]
    steps = sum(c.steps for c in clocks)
    out = {k: round(sum(getattr(c, k) for c in clocks) / steps * 1e3, 3) for k in ("python", "physics", "waiting")}
    out["idle"] = round(sum(gym_time - c.total for c in clocks) / steps * 1e3, 3)
    return out
