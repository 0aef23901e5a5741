"""Settings of the PPO baseline (paper Table 3), saved as ``config.yaml`` in each PPO run."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from supertrack.learn.config import build
from supertrack.learn.networks import NetConfig
from supertrack.math.targets import ALPHA
from supertrack.sim.step import GymConfig


@dataclass
class ActorConfig:
    """The policy: offsets from ``[Local(S), Local(K_next)]``, as SuperTrack's."""

    net: NetConfig = field(default_factory=lambda: NetConfig(2, 256))
    lr: float = 1e-4  # Adam
    noise: float = 0.2  # fixed standard deviation of the Gaussian over offsets


@dataclass
class CriticConfig:
    net: NetConfig = field(default_factory=lambda: NetConfig(2, 256))
    lr: float = 1e-3  # Adam


@dataclass
class PPOConfig:
    """Everything a PPO run needs. Table 3 where it speaks; rsl_rl's defaults where it does not
    (epochs, clip range, value-loss coefficient, gradient clip)."""

    algorithm: str = "ppo"
    data: list[str] = field(default_factory=lambda: ["deepmimic:walk"])
    character: str = "auto"
    # 256 characters x 32 steps = one update's 8,192 samples; two shards keep both cores busy while
    # collecting (PPO collects and learns in turn, so the learner does not need a core of its own).
    gym: GymConfig = field(default_factory=lambda: GymConfig(characters=256, threads=2, compile=True,
                                                             alpha=ALPHA))
    policy: ActorConfig = field(default_factory=ActorConfig)
    critic: CriticConfig = field(default_factory=CriticConfig)
    gamma: float = 0.99
    lam: float = 0.95  # GAE lambda
    samples_per_update: int = 8192
    batch: int = 512  # minibatch
    epochs: int = 5  # passes over each update's samples (rsl_rl's default; Table 3 does not say)
    clip: float = 0.2  # PPO ratio clip (rsl_rl's default)
    value_loss_coef: float = 1.0
    max_grad_norm: float = 1.0
    calibration_steps: int = 60  # zero-policy control steps whose errors set the reward weights
    threads: int = 2  # torch threads for the networks
    # The share of gathered episodes that the learner gets (the paper's §5.1.5 drops 70% at random):
    # each character's episode is kept or dropped when it starts, and an update waits for
    # ``samples_per_update`` kept samples in expectation (see ``rollout_steps``), so gathering is
    # 1 / keep_fraction times slower per update, as in the paper.
    keep_fraction: float = 1.0
    seed: int = 0
    log_every_s: float = 10.0
    checkpoint_every_s: float = 60.0
    snapshot_every_s: float = 0.0  # keep the policy every N s of the run's wall-clock in snapshots/ (0: off)

    @property
    def steps_per_update(self) -> int:
        """Steps of every character that make one update's ``samples_per_update`` samples."""
        return self.samples_per_update // self.gym.characters

    @property
    def rollout_steps(self) -> int:
        """Steps of every character gathered for one update: ``steps_per_update / keep_fraction``,
        of which the dropped episodes' steps are left out of the update."""
        return math.ceil(self.steps_per_update / self.keep_fraction - 1e-9)

    @property
    def minibatches(self) -> int:
        return self.samples_per_update // self.batch

    def validate(self) -> None:
        if self.samples_per_update % self.gym.characters:
            raise ValueError(f"samples_per_update ({self.samples_per_update}) must be a multiple of "
                             f"gym.characters ({self.gym.characters})")
        if not 0.0 < self.keep_fraction <= 1.0:
            raise ValueError(f"keep_fraction ({self.keep_fraction}) must be in (0, 1]")
        if self.samples_per_update % self.batch:
            raise ValueError(f"samples_per_update ({self.samples_per_update}) must be a multiple of "
                             f"batch ({self.batch})")


def fresh(data: str, seed: int) -> PPOConfig:
    """The config of a new PPO run as ``baseline ppo`` makes it, before ``--set``."""
    cfg = PPOConfig(data=[data], seed=seed)
    cfg.gym.seed = seed
    return cfg


def load_yaml(path: Path) -> PPOConfig:
    return from_dict(yaml.safe_load(Path(path).read_text()))


def from_dict(d: dict) -> PPOConfig:
    """Inverse of :func:`supertrack.learn.config.to_dict` (unknown keys are an error)."""
    return build(PPOConfig, d)


def is_ppo(d: dict) -> bool:
    """Whether a loaded ``config.yaml`` is a PPO run's."""
    return d.get("algorithm") == "ppo"
