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


def test_bench_gym_on_rough_ground_with_boxes_from_the_command_line(tmp_path, capsys):
    """`bench gym --terrain rough --boxes 5` measures that gym and says so in its JSON."""
    import json

    from conftest import synthetic_clip

    from supertrack.cli import main
    from supertrack.mocap.bvh import write_bvh

    take = write_bvh(synthetic_clip(240), tmp_path / "walk.bvh")
    assert main(["bench", "gym", "--data", str(take), "--characters", "4", "--threads", "1", "--seconds", "1",
                 "--no-compile", "--terrain", "rough", "--terrain-amplitude", "0.03", "--boxes", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["terrain"]["kind"] == "rough" and out["terrain"]["amplitude"] == 0.03 and out["boxes"]["mass"] == 5.0
    assert out["samples_per_s"] > 0 and out["raw_physics_samples_per_s"] > 0
