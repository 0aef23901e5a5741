"""Training configuration: typed dataclasses, two presets, saved as ``config.yaml`` in each run."""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from supertrack.learn.networks import NetConfig
from supertrack.sim.step import GymConfig


@dataclass
class WorldModelConfig:
    """World model training (Algorithm 1)."""

    net: NetConfig = field(default_factory=NetConfig)
    batch: int = 256  # windows per step
    window: int = 8  # frames per window
    lr: float = 1e-3  # learning rate
    optimizer: str = "radam"  # adam | radam (Table 1) | muon (hidden matrices; Adam for the rest)
    beta1: float = 0.9
    beta2: float = 0.999
    updates: int = 1  # world-model steps (each on a fresh batch) per training iteration
    predicts: str = "acceleration"  # or "velocity": the next velocities, integrated the same way (§6)


@dataclass
class PolicyConfig:
    """Policy training (Algorithm 2)."""

    net: NetConfig = field(default_factory=NetConfig)
    batch: int = 128  # windows per step
    window: int = 32  # frames per window
    lr: float = 1e-4  # learning rate
    optimizer: str = "radam"  # adam | radam (Table 1) | muon (hidden matrices; Adam for the rest)
    beta1: float = 0.9
    beta2: float = 0.999
    sigma: float = 0.1  # offset noise, in training and in the gym
    grad_clip: float = 1.0  # gradient norm clip (0: off)
    init_scale: float = 0.01  # the last layer's initial weights x this, bias 0: the first policy is ~plain PD
    lr_boost: float = 1.0  # learning rate x this until the training curve first passes lr_boost_until
    lr_boost_until: float = 0.75  # normalised episode length (gym, with noise) that ends the boost
    lr_boost_ramp: int = 300  # iterations over which the boost ramps back to x1
    # The learning rate x lr_late from lr_late_after_min minutes of the run's clock on (resumes included),
    # reached linearly over lr_late_ramp_min minutes, then held (1: off). A lever for late swings of the curve.
    lr_late: float = 1.0
    lr_late_after_min: float = 15.0
    lr_late_ramp_min: float = 5.0
    window_grad_cap: float = 0.0  # cap each window's state gradient at this x the batch median (0: off)
    survival_weight: float = 0.0  # weight of the soft survival term of the imagined rollout (0: off)
    ema: float = 0.0  # decay of an average of the policy's weights, used by eval and export (0: off)
    # The average's decay ramps up as min(ema, (1 + t) / (10 + t)) at iteration t (TensorFlow's
    # ExponentialMovingAverage with num_updates), so the first minutes' average lags the trained weights less.
    ema_warmup: bool = False


@dataclass
class GathererConfig:
    """Gathering in other processes with Ray (:mod:`supertrack.learn.gatherers`); 0 gatherers: the gym
    runs in the learner's process."""

    count: int = 0  # Ray actors, each a gym of gym.characters / count characters
    address: str = ""  # a Ray cluster to join ("auto", "ray://host:10001", ...); "": a local Ray for the run
    threads: int = 1  # gym threads (shards) in each gatherer
    cpus: float = 1.0  # CPUs each gatherer asks Ray for
    max_failures: int = 3  # a gatherer's replacements dying before returning anything, in a row, stop the run


@dataclass
class LossScale:
    """A multiplier of each loss term's calibrated weight (1: as calibrated), e.g. ``--set
    loss_scale.lvel=5`` (the paper's Fig. 9 run): the world model's ``pos vel rot ang`` and the
    policy's ``lpos lvel lrot lang hei up``, drift ``rpos rrot`` (rough ground only) and regularisers
    ``lreg sreg``."""

    pos: float = 1.0
    vel: float = 1.0
    rot: float = 1.0
    ang: float = 1.0
    lpos: float = 1.0
    lvel: float = 1.0
    lrot: float = 1.0
    lang: float = 1.0
    hei: float = 1.0
    up: float = 1.0
    rpos: float = 1.0
    rrot: float = 1.0
    lreg: float = 1.0
    sreg: float = 1.0


@dataclass
class TrainConfig:
    """Everything a run needs; ``preset`` names where the defaults came from."""

    preset: str = "cpu"
    data: list[str] = field(default_factory=lambda: ["deepmimic:walk"])
    character: str = "auto"
    gym: GymConfig = field(default_factory=GymConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    # Loss weights, set once: "reference" from constant-velocity extrapolation of the first batch
    # (model-free); "first_batch" from the networks' own first losses (the world model one step
    # old). Regularisers at noise size in both.
    loss_weights: str = "reference"
    loss_scale: LossScale = field(default_factory=LossScale)
    buffer_frames: int = 150_000  # cyclic buffer capacity (Table 1; the cpu preset sizes it to its sample rate)
    min_buffer_frames: int = 2_000  # gather this much before the first update
    policy_lag: int = 1  # the gym's policy is refreshed every N updates (so at most N updates old)
    keep_fraction: float = 1.0  # fraction of gathered episodes kept in the buffer (§5.1.5)
    learner_threads: int = 1  # torch threads for the networks
    bf16: bool = False  # bfloat16 autocast for the networks on CPU
    compile: bool = True  # torch.compile the one-frame world-model and policy steps (~1 min to compile)
    # What is compiled as one graph: "frame" (each frame of both rollouts, called once per frame) or
    # "window" (each network's whole rollout, its noise drawn outside; fewer calls, longer compiles).
    compile_scope: str = "frame"
    # torch.compile's mode: "default", "reduce-overhead" (CUDA graphs on a GPU), "max-autotune",
    # "max-autotune-no-cudagraphs". Neither setting is measured on a GPU yet: bench train-step A/Bs them.
    compile_mode: str = "default"
    gym_steps_per_iteration: int = 4  # control steps the gym takes per training iteration (0: free-running)
    # The gym's steps in the learner's thread between updates (with learner_threads > 1 both phases
    # take every core in turn) instead of on a thread of their own beside the learner.
    gym_inline: bool = False
    gatherers: GathererConfig = field(default_factory=GathererConfig)  # the gym in Ray actors instead
    seed: int = 0
    log_every_s: float = 10.0
    checkpoint_every_s: float = 60.0
    snapshot_every_s: float = 0.0  # keep the networks every N s of the run's wall-clock in snapshots/ (0: off)
    max_bad_steps: int = 20  # consecutive non-finite losses before the run stops
    # Transfer (§5.2): a run folder (or checkpoint file) whose networks start this run, which of them
    # ("both", "world_model", "policy"), and what stays frozen ("none", or "policy-body": every
    # policy layer but the last). The optimisers start afresh; a resumed run keeps its own networks.
    init_from: str = ""
    init_parts: str = "both"
    freeze: str = "none"


def default_gym_threads(characters: int) -> int:
    """Gym shards (threads) on this machine: one per core, no more than there are characters."""
    return max(1, min(os.cpu_count() or 1, characters))


def preset(name: str) -> TrainConfig:
    """``cpu``: sizes for a 2-core machine; ``paper``: Table 1 exactly."""
    if name == "cpu":
        # The gym (1 shard of 64 characters) takes its 4 steps in the learner's thread between
        # updates, and the networks' maths runs on both cores (3.65 it/s against 3.13 with the gym
        # on a thread of its own and the networks on one core); 3 x 256 networks and small batches
        # keep an iteration under 0.3 s, so 15 minutes give ~3,000. Muon on the hidden matrices of
        # both networks and Adam (0.9, 0.95) on the rest, instead of RAdam, whose rectification
        # damps the first ~2,000 steps (with Muon the walk balances ~2.5 minutes sooner than with
        # Adam alone, 3 seeds each); the world model's learning rate 3x the paper's (the policy
        # learns through it, and its evaluation leaves plain PD's level only once the world model's
        # error has fallen: ~850 iterations at 1e-3, ~350 at 3e-3, on walk); a buffer that turns over every
        # ~120 iterations at 256 samples an iteration (the paper's 150,000 frames would hold ~590
        # iterations of data); a policy batch of 64 windows, not 128: ~1.2-1.3x the iterations in the
        # same minutes, every walk bar met in each seed (walk, 3 seeds against 3, interleaved); an
        # average of the policy's weights (0.995) for eval and export, which does not change what is
        # trained: 9-29% lower median joint rotation error from 5 minutes on (walk, 3 seeds), 7-15% from 10
        # (spinkick, 2 seeds), each against its own trained weights, lagging them before that; its
        # decay warmed up (min(0.995, (1+t)/(10+t))), which takes most of that lag out of the first
        # minutes (walk at 2.5 minutes, the average's episode length minus its own trained weights',
        # median over runs: -0.48 without, 3 runs; +0.03 with, 6 runs; not the same stretch of the day,
        # so not an A/B) and is the same rule after 1,790 iterations.
        # README: "Presets" has the figures.
        return TrainConfig(
            preset="cpu",
            gym=GymConfig(characters=64, threads=1, compile=False),
            gym_inline=True,
            learner_threads=2,
            world_model=WorldModelConfig(NetConfig(3, 256), batch=256, window=8, lr=3e-3, optimizer="muon",
                                         beta2=0.95),
            policy=PolicyConfig(NetConfig(3, 256), batch=64, window=32, lr=3e-4, optimizer="muon", beta2=0.95,
                                ema=0.995, ema_warmup=True),
            buffer_frames=30_000,
        )
    if name == "paper":
        return TrainConfig(
            preset="paper",
            # The gym on a thread of its own, its characters in a shard per core (the networks on the GPU).
            gym=GymConfig(characters=256, threads=default_gym_threads(256), compile=True),
            world_model=WorldModelConfig(NetConfig(5, 1024), batch=2048, window=8, lr=1e-3),
            policy=PolicyConfig(NetConfig(5, 1024), batch=1024, window=32, lr=1e-4),
            learner_threads=1,
        )
    raise ValueError(f"unknown preset {name!r}; known: ['cpu', 'paper']")


def fresh(preset_name: str, data: str | list[str], seed: int, characters: int | None = None) -> TrainConfig:
    """The config of a new run as ``train`` makes it, before ``--set``: the preset with the data spec,
    the seed (the learner's and the gym's) and, if given, the number of gym characters."""
    cfg = preset(preset_name)
    cfg.data = [data] if isinstance(data, str) else list(data)
    cfg.seed = cfg.gym.seed = seed
    if characters:
        cfg.gym.characters = characters
    return cfg


def differences(a, b) -> list[str]:
    """The dotted names of the settings in which config dataclasses ``a`` and ``b`` differ, each as
    ``name: a -> b``."""
    def flat(d: dict, prefix: str = "") -> dict:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    fa, fb = flat(to_dict(a)), flat(to_dict(b))
    return [f"{k}: {fa.get(k)!r} -> {fb.get(k)!r}" for k in sorted(fa.keys() | fb.keys()) if fa.get(k) != fb.get(k)]


def to_dict(cfg) -> dict:
    """Any config dataclass as nested dicts."""
    return dataclasses.asdict(cfg)


def build(cls, d: dict):
    """The config dataclass ``cls`` from nested dicts (inverse of :func:`to_dict`; unknown keys are an error)."""
    hints = typing.get_type_hints(cls)
    return cls(**{k: build(hints[k], v) if dataclasses.is_dataclass(hints.get(k)) and isinstance(v, dict) else v
                  for k, v in d.items()})


def from_dict(d: dict) -> TrainConfig:
    """Inverse of :func:`to_dict` (unknown keys are an error)."""
    return build(TrainConfig, d)


def save_yaml(cfg, path: Path) -> None:
    path.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))


def load_yaml(path: Path) -> TrainConfig:
    return from_dict(yaml.safe_load(path.read_text()))


def _fields(obj, prefix: str = "") -> list[str]:
    out = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out += _fields(v, f"{prefix}{f.name}.") if dataclasses.is_dataclass(v) else [prefix + f.name]
    return out


def apply_overrides(cfg, items: list[str]):
    """Set fields from ``key=value`` strings at any depth, e.g. ``policy.lr=1e-4``, ``gym.characters=32``.

    Values take the type of the field they replace: booleans are ``true``/``false`` (also 1/0,
    yes/no, on/off), numbers must parse, and a list (``data``) is set to the one item given, so
    ``data=deepmimic:walk,run`` is one data spec, as on ``train --data``. Anything else raises
    ``ValueError`` naming the key and what it takes; an unknown key lists the known ones.
    """
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"--set {item!r} is not KEY=VALUE")
        *path, name = key.split(".")
        obj = cfg
        for part in path:
            obj = getattr(obj, part, None)
        if obj is None or not dataclasses.is_dataclass(obj) or name not in {f.name for f in dataclasses.fields(obj)}:
            raise ValueError(f"unknown setting {key!r}; known: {_fields(cfg)}")
        setattr(obj, name, _parse(key, getattr(obj, name), text.strip()))
    return cfg


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def _parse(key: str, old, text: str):
    """``text`` as a value of the type of ``old`` (the setting's current value)."""
    if isinstance(old, bool):
        if text.lower() not in _TRUE + _FALSE:
            raise ValueError(f"setting {key!r} takes true or false, not {text!r}")
        return text.lower() in _TRUE
    if isinstance(old, int | float):
        try:
            return type(old)(text)
        except ValueError:
            kind = "an integer" if isinstance(old, int) else "a number"
            raise ValueError(f"setting {key!r} takes {kind}, not {text!r}") from None
    if isinstance(old, str):
        return text
    if isinstance(old, list):
        if not text:
            raise ValueError(f"setting {key!r} takes a value, not nothing")
        return [text]
    raise ValueError(f"setting {key!r} cannot be set from the command line")
