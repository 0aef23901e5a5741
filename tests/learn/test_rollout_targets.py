"""The policy's imagined rollout sends the world model the PD targets that the gym sends MuJoCo for the
same offsets and noise, hinges included (DeepMimic's knees and elbows: a synthetic motion on a bare
clone, the shared walk where it is)."""

from __future__ import annotations

import pytest
import torch
from conftest import deepmimic_walk, synthetic_clip, synthetic_deepmimic

from supertrack.character.character import Character
from supertrack.character.reference import build_reference
from supertrack.learn.features import Normalizer
from supertrack.learn.losses import policy_frame
from supertrack.learn.networks import NetConfig, Policy
from supertrack.sim.gym import Gym
from supertrack.sim.step import GymConfig
from supertrack.state import BodyState


def _synthetic(_):
    from supertrack.character.from_skeleton import build_from_skeleton

    clip = synthetic_clip()
    ch = build_from_skeleton(clip.skeleton, "syn", [clip])
    return ch, build_reference([clip], ch)


class SpyModel:
    """A world model that records the targets it is given and returns the state unchanged."""

    def step(self, x: BodyState, target_rot: torch.Tensor, target_vel: torch.Tensor, dt: float) -> BodyState:
        self.target_rot, self.target_vel = target_rot, target_vel
        return x


MAKERS = {"deepmimic_walk": lambda mp, _: deepmimic_walk(mp),
          "deepmimic_synthetic": lambda _, tmp: synthetic_deepmimic(tmp),
          "synthetic": lambda _, tmp: _synthetic(tmp)}


@pytest.mark.parametrize("targets", ["offset", "absolute"])
@pytest.mark.parametrize("which", list(MAKERS))
def test_rollout_targets_equal_the_gyms(which: str, targets: str, monkeypatch: pytest.MonkeyPatch, tmp_path):
    """For offset targets and for absolute ones (gym.targets)."""
    character: Character
    character, ref = MAKERS[which](monkeypatch, tmp_path)
    torch.manual_seed(0)
    pol = Policy(character.num_bodies, character.num_joints, NetConfig(2, 32),
                 Normalizer.empty(16 * character.num_bodies + 3), character.hinge_axes[1:], character.hinge_mask,
                 init_scale=30.0,  # large offsets, so that an unmasked sum would differ visibly
                 absolute=targets == "absolute")
    gym = Gym(character, ref, GymConfig(characters=6, threads=1, compile=False, targets=targets))
    try:
        shard = gym.shards[0]
        sim = shard.sim
        nxt = shard.kinematic(1)
        kin_next, k_rot, k_vel = nxt.kin, nxt.joint_rot, nxt.joint_vel
        noise = 0.1 * torch.randn(6, character.num_joints, 3)
        with torch.no_grad():
            o = pol(sim, kin_next)
            sent = shard.control(lambda s, k: o + noise)  # what the Collector's act gives the gym
            spy = SpyModel()
            policy_frame(pol, spy, sim, kin_next, k_rot, k_vel, noise, 1 / 60)
    finally:
        gym.close()
    assert torch.allclose(spy.target_rot, sent.rot, atol=1e-5)
    assert torch.allclose(spy.target_vel, sent.vel)
    if bool(character.hinge_mask.any()):
        unmasked = pol.targets(o + noise, k_rot)  # the old rollout's targets
        assert not torch.allclose(unmasked, sent.rot, atol=1e-3)
