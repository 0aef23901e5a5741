"""PPO on the SuperTrack gym with rsl_rl's PPO (its update, GAE, storage and Gaussian policy).

Our loop drives it by wall-clock budget: collect ``steps_per_update`` steps of every character
(8,192 samples), compute returns, update, log, checkpoint. With ``keep_fraction`` below 1 (the
paper's §5.1.5), each character's episode is kept or dropped as it starts, the rollout is
``1 / keep_fraction`` times longer, and the update sees the kept episodes' steps only
(:class:`KeptStorage`). The actor is rsl_rl's 2 x 256 ELU MLP
with a fixed standard deviation of 0.2; its mean is copied into a SuperTrack :class:`Policy` for the
checkpoint, so ``eval``, ``render`` and ``export`` take a PPO run like any other.

A run folder holds ``config.yaml`` (``algorithm: ppo``), ``character.xml``, ``metrics.jsonl`` (the
same keys as a SuperTrack run: ``seconds``, ``normalized_episode_length`` of the gym's episodes,
with the policy's exploration noise), TensorBoard logs under ``tb/`` and ``checkpoint.pt``.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.modules.distribution import GaussianDistribution
from rsl_rl.storage import RolloutStorage

from supertrack.baseline.config import PPOConfig
from supertrack.baseline.env import TrackingEnv
from supertrack.baseline.reward import reward_scale
from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint
from supertrack.learn.config import save_yaml, to_dict
from supertrack.learn.features import Normalizer, fit_stats
from supertrack.learn.networks import Policy
from supertrack.learn.runlog import Budget, RunLog, drive
from supertrack.sim.gym import Gym
from supertrack.sim.step import policy_ground, sees_drift

OBS_GROUPS = {"actor": ["policy"], "critic": ["policy"]}


def build_policy(cfg: PPOConfig, character: Character, state_norm: Normalizer) -> Policy:
    """The deterministic policy (the actor's mean) in SuperTrack's form: it sees the heights above the
    ground and, where the gym ends episodes on the roots' drift (:func:`~supertrack.sim.step.sees_drift`),
    the drift, as SuperTrack's does (:func:`~supertrack.sim.step.policy_ground`)."""
    return Policy(character.num_bodies, character.num_joints, cfg.policy.net, state_norm,
                  character.hinge_axes[1:], character.hinge_mask, cfg.gym.alpha, absolute=cfg.gym.targets == "absolute",
                  ground=policy_ground(cfg.gym), drift=sees_drift(cfg.gym))


class KeptStorage(RolloutStorage):
    """rsl_rl's rollout storage with a flag per transition, ``kept`` ``[T, N]``: whether its episode
    reaches the learner. Returns are computed over all of them as rsl_rl does (no bootstrap crosses
    an episode's end, so a dropped episode gives its neighbours nothing); the update's minibatches,
    ``num_mini_batches`` as always, are drawn from the kept transitions only, with the advantages
    normalised over those alone. With every transition kept it is rsl_rl's storage unchanged."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.kept = torch.ones(self.num_transitions_per_env, self.num_envs, dtype=torch.bool, device=self.device)

    def mini_batch_generator(self, num_mini_batches: int, num_epochs: int = 8):
        if bool(self.kept.all()):
            yield from super().mini_batch_generator(num_mini_batches, num_epochs)
            return
        kept = self.kept.flatten().nonzero().squeeze(1)  # [K] into the flattened [T * N]
        n = len(kept)
        if n < num_mini_batches:  # (a tiny gym that dropped nearly everything): no update this time
            return
        obs = self.observations.flatten(0, 1)[kept]
        actions, values, returns = (t.flatten(0, 1)[kept] for t in (self.actions, self.values, self.returns))
        log_prob = self.actions_log_prob.flatten(0, 1)[kept]
        dist = tuple(p.flatten(0, 1)[kept] for p in self.distribution_params)
        adv = returns - values
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        order = torch.randperm(n, device=self.device)  # one order for every epoch, as rsl_rl's
        for _ in range(num_epochs):
            for i in range(num_mini_batches):
                idx = order[i * n // num_mini_batches:(i + 1) * n // num_mini_batches]
                yield RolloutStorage.Batch(observations=obs[idx], actions=actions[idx], values=values[idx],
                                           advantages=adv[idx], returns=returns[idx],
                                           old_actions_log_prob=log_prob[idx],
                                           old_distribution_params=tuple(p[idx] for p in dist))


def build_ppo(cfg: PPOConfig, env: TrackingEnv) -> PPO:
    """rsl_rl's actor, critic, storage and PPO with Table 3's settings.

    rsl_rl has one Adam over both networks; it is replaced by one with a learning rate per network
    (1e-4 policy, 1e-3 critic), and the learning-rate schedule is fixed so it stays so.
    """
    obs = env.get_observations()
    actor = MLPModel(obs, OBS_GROUPS, "actor", env.num_actions,
                     hidden_dims=[cfg.policy.net.units] * cfg.policy.net.layers, activation="elu",
                     distribution_cfg={"class_name": GaussianDistribution, "init_std": cfg.policy.noise,
                                       "learn_std": False})
    # The first policy is close to plain PD towards the mocap, as with Stable-Baselines3's default
    # initialisation of a PPO policy's last layer (gain 0.01); from rsl_rl's default the offsets
    # start large and the characters fall at once.
    with torch.no_grad():
        actor.mlp.output_layer.weight.mul_(0.01)
        actor.mlp.output_layer.bias.zero_()
    critic = MLPModel(obs, OBS_GROUPS, "critic", 1,
                      hidden_dims=[cfg.critic.net.units] * cfg.critic.net.layers, activation="elu")
    storage = KeptStorage("rl", env.num_envs, cfg.rollout_steps, obs, [env.num_actions], "cpu")
    alg = PPO(actor, critic, storage, num_learning_epochs=cfg.epochs, num_mini_batches=cfg.minibatches,
              clip_param=cfg.clip, gamma=cfg.gamma, lam=cfg.lam, value_loss_coef=cfg.value_loss_coef,
              entropy_coef=0.0, learning_rate=cfg.policy.lr, max_grad_norm=cfg.max_grad_norm,
              schedule="fixed", device="cpu")
    alg.optimizer = torch.optim.Adam([
        {"params": [p for p in actor.parameters() if p.requires_grad], "lr": cfg.policy.lr},
        {"params": list(critic.parameters()), "lr": cfg.critic.lr},
    ])
    return alg


def copy_actor_into(policy: Policy, actor: MLPModel) -> Policy:
    """The actor's MLP (Linear/ELU layers, same indices as :func:`~supertrack.learn.networks.mlp`)
    into ``policy.net``."""
    policy.net.load_state_dict(actor.mlp.state_dict())
    return policy


class PPOTrainer:
    """Owns the loop; see the module docstring."""

    def __init__(self, cfg: PPOConfig, character: Character, reference: Reference, out: Path,
                 resume: bool = False, progress=print):
        try:
            cfg.validate()
        except ValueError as e:
            raise SupertrackError(str(e)) from None
        self.cfg = cfg
        self.character = character
        self.out = Path(out)
        self.progress = progress
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(max(1, cfg.threads))
        ckpt_path = self.out / checkpoint.CHECKPOINT
        state = checkpoint.load(ckpt_path) if resume and ckpt_path.exists() else None
        if resume and state is None:
            raise SupertrackError(f"--resume: no checkpoint in {self.out}")
        stats = fit_stats(reference, character)
        self.policy = build_policy(cfg, character, stats.state)
        self.gym = Gym(character, reference, cfg.gym)
        self.env = TrackingEnv(self.gym, self.policy, state["reward_weights"] if state else None,
                               reward_scale(cfg.gamma))
        self.alg = build_ppo(cfg, self.env)
        self.drop_gen = torch.Generator().manual_seed(cfg.seed + 2)
        self.episode_kept = self._draw_kept(self.env.num_envs)  # [N] whether each character's episode is kept
        self.iteration, self.samples_before, self.seconds_before = 0, 0, 0.0
        if state:
            self.policy.load_state_dict(state["policy"])
            self.alg.load(state["rsl_rl"], None, strict=True)
            self.iteration = int(state["iteration"])
            self.samples_before = int(state["samples"])
            self.seconds_before = float(state["seconds"])
            torch.set_rng_state(state["torch_rng"])
        self.snapshot_clock = checkpoint.SnapshotClock(cfg.snapshot_every_s, self.seconds_before)
        self.out.mkdir(parents=True, exist_ok=True)
        save_yaml(cfg, self.out / "config.yaml")
        (self.out / "character.xml").write_text(character.mjcf)
        self.log = RunLog(self.out, progress)

    @property
    def samples(self) -> int:
        return self.samples_before + self.env.samples

    @property
    def seconds(self) -> float:
        return self.seconds_before + (time.time() - self._t0 if hasattr(self, "_t0") else 0.0)

    def state_dict(self) -> dict:
        copy_actor_into(self.policy, self.alg.get_policy())
        return {
            "algorithm": "ppo",
            "config": to_dict(self.cfg),
            "character": self.character.name,
            "iteration": self.iteration,
            "samples": self.samples,
            "seconds": self.seconds,
            "policy": self.policy.state_dict(),
            "rsl_rl": self.alg.save(),
            "reward_weights": self.env.weights,
            "torch_rng": torch.get_rng_state(),
        }

    def save(self) -> None:
        if not checkpoint.all_finite(self.alg.get_policy()):
            self.progress("not writing a checkpoint: the policy holds non-finite values")
            return
        checkpoint.save_atomic(self.state_dict(), self.out / checkpoint.CHECKPOINT)

    def _draw_kept(self, n: int) -> torch.Tensor:
        """Whether each of ``n`` new episodes reaches the learner (all, at keep_fraction 1)."""
        if self.cfg.keep_fraction >= 1.0:
            return torch.ones(n, dtype=torch.bool)
        return torch.rand(n, generator=self.drop_gen) < self.cfg.keep_fraction

    def iterate(self, obs):
        """One PPO iteration: a rollout of ``rollout_steps`` steps, returns, update."""
        alg = self.alg
        storage: KeptStorage = alg.storage
        with torch.inference_mode():
            reward_sum = 0.0
            for _ in range(self.cfg.rollout_steps):
                actions = alg.act(obs)
                obs, rewards, dones, extras = self.env.step(actions)
                alg.process_env_step(obs, rewards, dones, extras)  # stores the transition at storage.step - 1
                storage.kept[storage.step - 1] = self.episode_kept
                ended = dones.bool().view(-1)
                if bool(ended.any()):
                    self.episode_kept[ended] = self._draw_kept(int(ended.sum()))
                reward_sum += float(rewards.mean())
            alg.compute_returns(obs)
        kept_share = float(storage.kept.float().mean())
        losses, _ = alg.update()
        self.iteration += 1
        return obs, {f"ppo/{k}": float(v) for k, v in losses.items()} | {
            "ppo/reward": reward_sum / self.cfg.rollout_steps, "ppo/kept_share": kept_share}

    def run(self, minutes: float | None = None, iterations: int | None = None) -> dict:
        """Train until the time or iteration budget (of this call) is spent, or Ctrl-C."""
        budget = Budget.start(minutes, iterations, self.iteration)
        self._t0 = budget.t0
        try:
            logged = drive(self, budget, self.cfg.log_every_s, self.cfg.checkpoint_every_s, self.progress)
        finally:
            self.log.close()
        return {"iterations": self.iteration, "samples": self.samples,
                "normalized_episode_length": self.env.normalized_episode_length, **logged}

    def prepare(self, budget: Budget) -> None:
        """The reward's weights from the zero policy (on a fresh run), and the first observations."""
        if self.env.weights is None:
            w = self.env.calibrate(self.cfg.calibration_steps)
            self.progress("reward weights from the zero policy: " + " ".join(f"{k}={v:.3g}" for k, v in w.items()))
        self._obs = self.env.get_observations()
        self.alg.train_mode()

    def step(self) -> dict:
        """One PPO iteration (:meth:`iterate`); non-finite losses stop the run; on its cadence, a snapshot."""
        self._obs, terms = self.iterate(self._obs)
        if not all(math.isfinite(v) for v in terms.values()):
            raise SupertrackError(f"iteration {self.iteration}: non-finite PPO losses {terms}; the last "
                                  f"good checkpoint is in {self.out}")
        if self.snapshot_clock.due(self.seconds):  # the run's time, resumes included
            checkpoint.save_snapshot(self.out, checkpoint.networks(self.state_dict()), self.seconds / 60.0)
        return terms

    def close(self) -> None:
        self.gym.close()

    def write_log(self, terms: dict, budget: Budget) -> None:
        row = {"iteration": self.iteration, "samples": self.samples, "seconds": round(self.seconds, 1),
               "normalized_episode_length": self.env.normalized_episode_length, **terms}
        self.log.write(row, budget, {"ppo": terms})
