"""Tests of ``supertrack bench gym``'s measurement: its figures agree with each other and with the gym."""

from __future__ import annotations

import pytest

from supertrack.bench.gym import bench_gym
from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.sim.gym import Gym
from supertrack.sim.step import GymConfig


@pytest.fixture
def gym(character: Character, reference: Reference):
    g = Gym(character, reference, GymConfig(characters=8, threads=2, max_frames=24))
    yield g
    g.close()


def test_bench_figures_are_consistent(gym: Gym):
    """The ratio is gym over raw; episodes reached the buffer; a shard's step splits into Python,
    physics, waiting and idle, all of them measured (none negative)."""
    out = bench_gym(gym, seconds=1.0, buffer_frames=500, progress=lambda *_: None)
    assert out["characters"] == 8 and out["threads"] == 2 and out["cpu"]
    assert out["ratio"] == pytest.approx(out["samples_per_s"] / out["raw_physics_samples_per_s"], abs=1e-3)
    assert out["episodes"] > 0 and out["buffer_frames"] > 0
    assert 0.0 < out["normalized_episode_length"] <= 1.0
    t = out["shard_ms_per_step"]
    assert t["physics"] > 0 and t["python"] > 0 and t["waiting"] >= 0 and t["idle"] >= 0
