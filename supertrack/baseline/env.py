"""The gym as an rsl_rl ``VecEnv``: actions are PD offsets, observations the SuperTrack policy's input.

Same gym as SuperTrack's (reference-state starts, terminations, PD at 240 Hz): the characters are
split in ``gym.threads`` shards stepped on a thread pool. ``step(actions [N, 3 J])`` sets the
targets ``exp(alpha/2 o) (x) k``, steps the physics, and returns the observations
``[Local(S_{t+1}), Local(K_{t+2})]`` (normalised with the reference's statistics), the rewards of
:mod:`supertrack.baseline.reward` on ``(S_{t+1}, K_{t+1})``, the dones, and ``time_outs`` (the
512-frame cap or a clip's end: bootstrapped, not failures).
"""

from __future__ import annotations

from collections import deque

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict
from torch import Tensor

from supertrack.baseline.reward import calibrate_weights, reward, tracking_terms
from supertrack.learn.networks import Policy
from supertrack.sim.gym import Gym
from supertrack.sim.shard import GymShard
from supertrack.state import BodyState


class TrackingEnv(VecEnv):
    """``gym``'s characters as rsl_rl environments; ``features`` is the policy's input function."""

    def __init__(self, gym: Gym, features: Policy, weights: dict[str, float] | None, w_rew: float):
        self.gym = gym
        self.features = features
        self.weights = weights  # None until calibrated (see calibrate())
        self.w_rew = w_rew
        self.num_envs = gym.num_characters
        self.num_actions = 3 * gym.character.num_joints
        self.max_episode_length = gym.cfg.max_frames or 512
        self.device = "cpu"
        self.cfg = gym.cfg
        self.slices: list[slice] = []
        at = 0
        for shard in gym.shards:
            n = len(shard.models)
            self.slices.append(slice(at, at + n))
            at += n
        self.terms: dict[str, Tensor] = {}  # of the last step, [N] each
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long)
        self.recent_lengths: deque[int] = deque(maxlen=200)  # frames of recently finished episodes
        self.samples = 0

    # -- observations ---------------------------------------------------------------------------
    def get_observations(self) -> TensorDict:
        sims, kins = [], []
        for shard in self.gym.shards:
            sims.append(shard.sim)
            kins.append(shard.kin_next)
        obs = self.features.features(BodyState.cat(sims), BodyState.cat(kins))
        return TensorDict({"policy": obs}, batch_size=[self.num_envs])

    # -- stepping ---------------------------------------------------------------------------------
    def _shard_step(self, shard: GymShard, offsets: Tensor, inference: bool) -> tuple[Tensor, dict[str, Tensor]]:
        """One step of one shard (in a pool thread, in the caller's inference mode): its rewards and terms."""
        out: dict[str, Tensor] = {}

        def after_physics(sim: BodyState, kin: BodyState) -> None:
            out.update(tracking_terms(sim, kin))

        with torch.inference_mode(inference), shard.exclusive():
            episodes = shard.step(lambda s, k: offsets, after_physics)
            rewards = reward(out, self.weights, self.w_rew) if self.weights is not None else torch.zeros(len(offsets))
        self.recent_lengths.extend(ep.length - 1 for ep in episodes)
        return rewards, out

    def step(self, actions: Tensor) -> tuple[TensorDict, Tensor, Tensor, dict]:
        offsets = actions.reshape(self.num_envs, -1, 3).float()
        mode = torch.is_inference_mode_enabled()
        jobs = [(shard, offsets[rows], mode) for shard, rows in zip(self.gym.shards, self.slices, strict=True)]
        if self.gym.executor is None:
            results = [self._shard_step(*job) for job in jobs]
        else:
            results = [f.result() for f in [self.gym.executor.submit(self._shard_step, *job) for job in jobs]]
        rewards = torch.cat([r for r, _ in results])
        self.terms = {k: torch.cat([t[k] for _, t in results]) for k in results[0][1]}
        dones = torch.cat([s.done for s in self.gym.shards])
        time_outs = torch.cat([s.timed_out for s in self.gym.shards])
        self.episode_length_buf = torch.where(dones, 0, self.episode_length_buf + 1)
        self.samples += self.num_envs
        return self.get_observations(), rewards, dones.long(), {"time_outs": time_outs}

    @torch.no_grad()
    def calibrate(self, steps: int) -> dict[str, float]:
        """Set the reward weights from ``steps`` control steps of the zero policy (plain PD on the
        mocap; see :func:`~supertrack.baseline.reward.calibrate_weights`), then restart every
        character at a fresh reference start."""
        seen: dict[str, list[Tensor]] = {}
        for _ in range(steps):
            self.step(torch.zeros(self.num_envs, self.num_actions))
            for k, v in self.terms.items():
                seen.setdefault(k, []).append(v[torch.isfinite(v)])
        self.weights = calibrate_weights({k: torch.cat(v) for k, v in seen.items()})
        for shard in self.gym.shards:
            shard.reset(torch.arange(len(shard.models)))
        self.episode_length_buf.zero_()
        self.recent_lengths.clear()
        self.samples = 0
        return self.weights

    @property
    def normalized_episode_length(self) -> float:
        if not self.recent_lengths:
            return float("nan")
        return sum(self.recent_lengths) / len(self.recent_lengths) / self.max_episode_length
