"""The gym as an rsl_rl environment: observations, rewards per character, dones, time-outs, calibration."""

from __future__ import annotations

import pytest
import torch

from supertrack.baseline.env import TrackingEnv
from supertrack.baseline.reward import reward, reward_scale, tracking_terms
from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.learn.features import fit_stats
from supertrack.learn.losses import POLICY_TERMS
from supertrack.learn.networks import NetConfig, Policy
from supertrack.sim.gym import Gym
from supertrack.sim.step import GymConfig

N = 6


def make_env(character: Character, reference: Reference, threads: int = 2, **gym) -> TrackingEnv:
    g = Gym(character, reference, GymConfig(characters=N, threads=threads, **gym))
    pol = Policy(character.num_bodies, character.num_joints, NetConfig(1, 16), fit_stats(reference, character).state,
                 character.hinge_axes[1:], character.hinge_mask)
    return TrackingEnv(g, pol, {k: 1.0 for k in POLICY_TERMS}, reward_scale(0.99))


@pytest.fixture
def env(character: Character, reference: Reference):
    e = make_env(character, reference)
    yield e
    e.gym.close()


def test_observations_are_the_policy_input(env: TrackingEnv, character: Character):
    obs = env.get_observations()["policy"]
    assert obs.shape == (N, 2 * (16 * character.num_bodies + 3))
    shard = env.gym.shards[1]
    rows = env.slices[1]
    assert torch.allclose(obs[rows], env.features.features(shard.sim, shard.kinematic(1).kin))


def test_step_rewards_each_character_on_its_new_state(env: TrackingEnv):
    zeros = torch.zeros(N, env.num_actions)
    obs, rewards, dones, extras = env.step(zeros)
    assert rewards.shape == (N,) and dones.shape == (N,) and extras["time_outs"].shape == (N,)
    assert bool(((rewards > 0) & (rewards <= env.w_rew)).all())
    assert not bool(dones.any())  # nothing ends in the first frame
    for shard, rows in zip(env.gym.shards, env.slices, strict=True):
        # Nobody was reset, so each shard still holds (S_{t+1}, K_{t+1}).
        expected = reward(tracking_terms(shard.sim, shard._kin_now), env.weights, env.w_rew)
        assert torch.allclose(rewards[rows], expected)
    assert env.samples == N


def test_the_frame_cap_is_a_time_out(character: Character, reference: Reference):
    env = make_env(character, reference, max_frames=10)
    for shard in env.gym.shards:  # from the clip's start, so that no clip ends within the 10 frames
        n = len(shard.models)
        shard.place(torch.arange(n), torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long))
    try:
        for i in range(10):
            _, _, dones, extras = env.step(torch.zeros(N, env.num_actions))
            assert bool(dones.all()) == (i == 9)
        assert bool(extras["time_outs"].all())
        assert list(env.recent_lengths) == [10] * N
        assert int(env.episode_length_buf.max()) == 0
    finally:
        env.gym.close()


def test_a_fall_is_done_and_not_a_time_out(character: Character, reference: Reference):
    env = make_env(character, reference, threads=1)
    try:
        fell = torch.zeros(N, dtype=torch.bool)
        for _ in range(200):
            _, _, dones, extras = env.step(torch.full((N, env.num_actions), 1.5))
            assert not bool((extras["time_outs"] & ~dones.bool()).any())
            fell |= dones.bool() & ~extras["time_outs"]
        assert bool(fell.all())
    finally:
        env.gym.close()


def test_calibration_sets_weights_and_restarts(character: Character, reference: Reference):
    env = make_env(character, reference)
    env.weights = None
    try:
        _, rewards, _, _ = env.step(torch.zeros(N, env.num_actions))
        assert float(rewards.abs().sum()) == 0.0  # no weights, no reward yet
        w = env.calibrate(20)
        assert set(w) == set(POLICY_TERMS) and all(v > 0 for v in w.values())
        assert env.samples == 0 and not env.recent_lengths
        assert all(int(s.slots.length.max()) == 0 for s in env.gym.shards)
    finally:
        env.gym.close()
