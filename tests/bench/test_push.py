"""The push benchmark: the force lands where it says, a big push knocks characters over where none does not, the
sizes and directions are seeded, and the largest survived is read as DeepMimic does."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from supertrack.bench import push as bp
from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.sim.shard import GymShard
from supertrack.sim.step import GymConfig, zero_policy


def test_the_push_is_a_force_at_the_root_bodys_origin(character: Character, reference: Reference):
    """shard.push(F) puts F on the free joint's translational dofs for every substep, which is what MuJoCo's own
    mj_applyFT gives for a world force at the root body's origin; push(None) takes it away."""
    shard = GymShard(character, reference, GymConfig(compile=False), 3, seed=0)
    force = torch.tensor([[100.0, 0.0, 0.0], [0.0, -50.0, 0.0], [0.0, 0.0, 0.0]])
    shard.push(force)
    assert np.allclose(shard._control[:, :, 0:3], force.numpy()[:, None, :]) and not shard._control[:, :, 3:6].any()
    model, data = shard.model, mujoco.MjData(shard.model)
    mujoco.mj_forward(model, data)
    qfrc = np.zeros(model.nv)
    mujoco.mj_applyFT(model, data, np.array([100.0, 0.0, 0.0]), np.zeros(3), data.xpos[1].copy(), 1, qfrc)
    assert np.allclose(qfrc[:3], [100.0, 0.0, 0.0]) and np.allclose(qfrc[3:], 0.0, atol=1e-9)
    shard.push(None)
    assert not shard._control[:, :, 0:6].any()


def test_directions_are_horizontal_unit_vectors_and_seeded():
    d = bp.push_directions(50, 3)
    assert torch.allclose(d.norm(dim=-1), torch.ones(50, dtype=torch.float64)) and not d[:, 2].any()
    assert torch.equal(d, bp.push_directions(50, 3)) and not torch.equal(d, bp.push_directions(50, 4))


class FakeRun:
    """What bench push reads of a run: the synthetic character, plain PD as its policy, falls checked early."""

    def __init__(self, character: Character, reference: Reference):
        self.character, self.reference, self.path, self.iteration = character, reference, "fake", 0
        self.config = type("Config", (), {"gym": GymConfig(compile=False, min_frames=6)})()
        self.models = type("Models", (), {"policy": staticmethod(zero_policy)})()


def test_a_big_push_knocks_characters_over_and_none_does_not(character: Character, reference: Reference):
    """Plain PD on the synthetic walk (70 kg): with no push most characters are up 0.4 s after; 5000 N for 0.2 s
    (14 m/s) knocks at least half as many more over."""
    run = FakeRun(character, reference)
    calm = bp.survive_push(run, 0.0, episodes=8, at_s=0.2, duration_s=0.2, after_s=0.4)
    hard = bp.survive_push(run, 5000.0, episodes=8, at_s=0.2, duration_s=0.2, after_s=0.4)
    assert calm["up_at_push"] == hard["up_at_push"] > 0  # the same starts until the push
    assert calm["survived"] >= 0.5 and hard["survived"] <= calm["survived"] - 0.5  # 5000 N for 0.2 s: 14 m/s
    again = bp.survive_push(run, 5000.0, episodes=8, at_s=0.2, duration_s=0.2, after_s=0.4)
    assert again == hard  # seeded: starts and directions


def test_the_largest_survived_push_stops_at_the_first_size_that_fails(character: Character, reference: Reference,
                                                                      monkeypatch: pytest.MonkeyPatch):
    survived = {0.0: 1.0, 100.0: 1.0, 200.0: 0.6, 300.0: 0.3, 400.0: 0.7}  # 400 N's luck does not count

    def fake(run, f, *args, **kwargs):
        return {"force_n": f, "up_at_push": 1.0, "survived": survived[f], "normalized_episode_length": 0.5}

    monkeypatch.setattr(bp, "survive_push", fake)
    res = bp.bench_push(FakeRun(character, reference), tuple(survived), progress=lambda m: None)
    assert res["largest_survived_by_all_n"] == 100.0 and res["largest_survived_by_half_n"] == 200.0
    assert [r["force_n"] for r in res["pushes"]] == list(survived)


def test_a_push_gives_the_body_the_impulse_over_its_mass(character: Character, reference: Reference):
    """1000 N along x for 0.2 s (12 control steps) on the 70 kg synthetic character: its root's x velocity grows by
    about F t / M = 2.9 m/s against the same start unpushed (within 15%: contacts take some)."""
    vel = []
    for f in (0.0, 1000.0):
        shard = GymShard(character, reference, GymConfig(compile=False), 2, seed=0)
        shard.place(torch.arange(2), torch.zeros(2, dtype=torch.long), torch.tensor([10, 10]))
        shard.push(torch.tensor([[f, 0.0, 0.0]] * 2))
        for _ in range(12):
            shard.control(zero_policy)
            sim = shard.advance()
        vel.append(float(sim.vel[0, 0, 0]))
    mass = float(shard.model.body_mass.sum())
    assert vel[1] - vel[0] == pytest.approx(1000.0 * 0.2 / mass, rel=0.15)
