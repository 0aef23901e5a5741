"""The training loop (§3.6): collect -> buffer -> world-model step -> policy step -> log -> checkpoint.

A run folder holds ``config.yaml``, ``character.xml``, ``metrics.jsonl``, TensorBoard logs under
``tb/`` and ``checkpoint.pt`` (written atomically; the buffer is not saved, it refills on resume).
"""

from __future__ import annotations

import contextlib
import copy
import math
import resource
import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference, joint_targets
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint
from supertrack.learn.buffer import Buffer
from supertrack.learn.collector import Collector
from supertrack.learn.config import TrainConfig, save_yaml, to_dict
from supertrack.learn.features import FeatureStats, Normalizer, fit_stats
from supertrack.learn.losses import (
    DRIFT_TERMS,
    POLICY_TERMS,
    LossWeights,
    policy_frame,
    policy_noise,
    policy_reference_terms,
    policy_rollout,
    regulariser_reference,
    tracking_terms,
    window_grad_norms,
    world_model_frame,
    world_model_loss,
    world_model_reference_terms,
    world_terms,
)
from supertrack.learn.networks import PREDICTS, Policy, WorldModel
from supertrack.learn.optim import OPTIMIZERS, make_optimizer, step_factor
from supertrack.learn.runlog import Budget, RunLog, drive
from supertrack.sim.gym import Gym
from supertrack.sim.step import policy_ground, sees_drift
from supertrack.sim.terrain import Ground

LOSS_WEIGHTS = ("reference", "first_batch")
BEST_MIN_EPISODES = 64  # gym episodes the training curve needs before best.pt is kept


def state_needs_grad(frame, at: int):
    """``frame`` called with its state (argument ``at``, a :class:`BodyState`) always contiguous and
    requiring grad. A window's first frame starts from a recorded state (a slice of the window, no
    grad), every later one from a predicted state (contiguous, grad), and torch.compile guards on
    both: without this each network's frame compiles twice, a minute more of cold compile on 2 cores.
    The first frame's input gradient is computed and dropped."""
    def call(*args):
        x = args[at]
        if not x.pos.requires_grad and torch.is_grad_enabled():
            args = (*args[:at], x.map(lambda t: t.detach().contiguous().requires_grad_()), *args[at + 1:])
        return frame(*args)
    return call


@dataclass
class Models:
    """The two networks of a run (normalisers inside them); a PPO run has no world model."""

    world_model: WorldModel | None
    policy: Policy


def build_models(cfg: TrainConfig, character: Character, stats: FeatureStats) -> Models:
    b, j = character.num_bodies, character.num_joints
    # rough ground: both networks see heights above it (§4.2); the policy, also the roots' drift (sees_drift: on
    # rough ground unless gym.drift_on_rough is off, on flat ground with gym.drift_on_flat)
    wm = WorldModel(b, j, cfg.world_model.net, stats, cfg.world_model.predicts, Ground.of(cfg.gym.terrain))
    pol = Policy(b, j, cfg.policy.net, stats.state, character.hinge_axes[1:], character.hinge_mask, cfg.gym.alpha,
                 init_scale=cfg.policy.init_scale, absolute=cfg.gym.targets == "absolute",
                 ground=policy_ground(cfg.gym), drift=sees_drift(cfg.gym))
    return Models(wm, pol)


def empty_stats(character: Character) -> FeatureStats:
    b, j = character.num_bodies, character.num_joints
    return FeatureStats(Normalizer.empty(16 * b + 3), Normalizer.empty(9 * j), Normalizer.empty(6 * b),
                        Normalizer.empty(6 * b))


INIT_PARTS = {"both": ("world_model", "policy"), "world_model": ("world_model",), "policy": ("policy",)}
FREEZE = ("none", "policy-body")
COMPILE_SCOPES = ("frame", "window")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


def check_config(cfg: TrainConfig) -> None:
    """Refuse settings with no meaning, in one line naming the setting."""
    if cfg.loss_weights not in LOSS_WEIGHTS:
        raise SupertrackError(f"loss_weights={cfg.loss_weights!r}: one of {list(LOSS_WEIGHTS)}")
    if cfg.world_model.predicts not in PREDICTS:
        raise SupertrackError(f"world_model.predicts={cfg.world_model.predicts!r}: one of {list(PREDICTS)}")
    for name, c in (("world_model", cfg.world_model), ("policy", cfg.policy)):
        if c.optimizer not in OPTIMIZERS:
            raise SupertrackError(f"{name}.optimizer={c.optimizer!r}: one of {list(OPTIMIZERS)}")
    if cfg.gym_inline and cfg.gym_steps_per_iteration <= 0:
        raise SupertrackError("gym_inline=true needs gym_steps_per_iteration >= 1 (an inline gym cannot free-run)")
    if not 0.0 <= cfg.policy.ema < 1.0:
        raise SupertrackError(f"policy.ema={cfg.policy.ema}: 0 (off) or a decay in (0, 1)")
    p = cfg.policy
    if not (p.lr_late > 0.0 and p.lr_late_after_min >= 0.0 and p.lr_late_ramp_min >= 0.0):
        raise SupertrackError(f"policy.lr_late={p.lr_late} must be above 0 (1: off), lr_late_after_min="
                              f"{p.lr_late_after_min} and lr_late_ramp_min={p.lr_late_ramp_min} 0 or more")
    if cfg.init_parts not in INIT_PARTS:
        raise SupertrackError(f"init_parts={cfg.init_parts!r}: one of {list(INIT_PARTS)}")
    if cfg.freeze not in FREEZE:
        raise SupertrackError(f"freeze={cfg.freeze!r}: one of {list(FREEZE)}")
    if cfg.compile_scope not in COMPILE_SCOPES:
        raise SupertrackError(f"compile_scope={cfg.compile_scope!r}: one of {list(COMPILE_SCOPES)}")
    if cfg.compile_mode not in COMPILE_MODES:
        raise SupertrackError(f"compile_mode={cfg.compile_mode!r}: one of {list(COMPILE_MODES)}")
    g = cfg.gatherers
    if g.count < 0 or g.threads < 1 or g.cpus <= 0 or g.max_failures < 1:
        raise SupertrackError(f"gatherers: count >= 0, threads >= 1, cpus > 0 and max_failures >= 1 (got count "
                              f"{g.count}, threads {g.threads}, cpus {g.cpus}, max_failures {g.max_failures})")


class Trainer:
    """Owns the loop; the gym runs in a :class:`Collector`, inline between updates (``gym_inline``)
    or on a thread of its own beside the learner."""

    def __init__(self, cfg: TrainConfig, character: Character, reference: Reference, out: Path,
                 resume: bool = False, progress=print):
        check_config(cfg)
        self.cfg = cfg
        self.character = character
        self.out = Path(out)
        self.progress = progress
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(max(1, cfg.learner_threads))
        self.dt = 1.0 / reference.fps
        ckpt_path = self.out / checkpoint.CHECKPOINT
        self.state = checkpoint.load(ckpt_path) if resume and ckpt_path.exists() else None
        if resume and self.state is None:
            raise SupertrackError(f"--resume: no checkpoint in {self.out}")
        stats = empty_stats(character) if self.state else fit_stats(reference, character)
        # The networks train on CUDA when there is one; the gym and its copy of the policy stay on the CPU.
        self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.models = build_models(cfg, character, stats)
        if cfg.init_from and self.state is None:
            self._init_from(Path(cfg.init_from), cfg.init_parts)
        if cfg.freeze == "policy-body":  # every policy layer but the last (transfer, §5.2)
            for m in [m for m in self.models.policy.net if isinstance(m, torch.nn.Linear)][:-1]:
                m.requires_grad_(False)
        self.models.world_model.to(self.device)
        self.models.policy.to(self.device)
        wc, pc = cfg.world_model, cfg.policy
        self.wm_opt = make_optimizer(self.models.world_model.net, wc.optimizer, wc.lr, (wc.beta1, wc.beta2))
        self.pol_opt = make_optimizer(self.models.policy.net, pc.optimizer, pc.lr, (pc.beta1, pc.beta2))
        # An average of the policy's weights (cfg.policy.ema), which evaluation and export use.
        self.policy_ema = copy.deepcopy(self.models.policy).requires_grad_(False) if pc.ema > 0 else None
        self.boost_ended_at: int | None = None  # iteration at which the curve first passed lr_boost_until
        self.best_curve = -math.inf  # the training curve's value when best.pt was written
        self.diag: dict[str, float] = {}  # what tells the causes of slow learning apart (logged)
        self.wm_weights, self.pol_weights = LossWeights(), LossWeights()
        self.loss_scale = asdict(cfg.loss_scale)  # per-term multipliers, read once (not per step)
        # torch.compile of the one-frame steps removes most of eager PyTorch's per-op overhead; of the
        # window-level loss terms, the passes over the whole window. compile_scope=window compiles each
        # network's whole rollout instead (one graph a step: what CUDA graphs need to pay off).
        mode = None if cfg.compile_mode == "default" else cfg.compile_mode
        compiled = (lambda f: torch.compile(f, dynamic=False, mode=mode)) if cfg.compile else (lambda f: f)
        self.window_scope = cfg.compile_scope == "window"
        per_frame = (lambda f: f) if self.window_scope else compiled
        one_graph = state_needs_grad if cfg.compile and not self.window_scope else (lambda f, at: f)
        self.wm_frame, self.wm_terms = one_graph(per_frame(world_model_frame), 1), per_frame(world_terms)
        self.pol_frame, self.pol_track = one_graph(per_frame(policy_frame), 2), per_frame(tracking_terms)
        self.wm_loss = compiled(world_model_loss) if self.window_scope else world_model_loss
        self.pol_rollout = compiled(policy_rollout) if self.window_scope else policy_rollout
        self.cuda_graphs = cfg.compile and mode == "reduce-overhead" and self.device.type == "cuda"
        self.iteration, self.samples_before, self.seconds_before = 0, 0, 0.0
        self.bad_steps = 0
        if self.state:
            self._restore(self.state)
        self.buffer = Buffer(cfg.buffer_frames, character.num_bodies, character.num_joints, seed=cfg.seed)
        # The log's diagnostics draw their windows with a generator of their own: logging, which comes
        # every log_every_s of wall-clock, must not change which windows the training steps see.
        self.diag_gen = torch.Generator().manual_seed(cfg.seed + 2)
        self.snapshot_clock = checkpoint.SnapshotClock(cfg.snapshot_every_s, self.seconds_before)
        given = self.iteration or (cfg.init_from and "policy" in INIT_PARTS[cfg.init_parts])  # else: the zero policy
        steps = max(1, cfg.gym_steps_per_iteration)
        if cfg.gatherers.count > 0:  # the gym in Ray actors; Ray imported only then
            from supertrack.learn.gatherers import Gatherers

            self.gym = None
            self.collector = Gatherers(character, reference, cfg.gym, cfg.gatherers, self.models.policy, not given,
                                       cfg.policy.sigma, cfg.keep_fraction, seed=cfg.seed + 1, steps_per_pull=steps,
                                       version=self.iteration, progress=progress)
        else:
            self.gym = Gym(character, reference, cfg.gym)
            self.collector = Collector(self.gym, self.models.policy if given else None, cfg.policy.sigma,
                                       cfg.keep_fraction, seed=cfg.seed + 1, steps_per_pull=steps,
                                       inline=cfg.gym_inline, version=self.iteration)
        self.lags: deque[int] = deque(maxlen=200)  # learner updates since the policy of each new episode's end
        self.recent_lengths: deque[int] = deque(maxlen=200)
        self.out.mkdir(parents=True, exist_ok=True)
        save_yaml(cfg, self.out / "config.yaml")
        (self.out / "character.xml").write_text(character.mjcf)
        self.log = RunLog(self.out, progress)

    # -- state --------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "config": to_dict(self.cfg),
            "character": self.character.name,
            "iteration": self.iteration,
            "samples": self.samples,
            "seconds": self.seconds,
            "world_model": self.models.world_model.state_dict(),
            "policy": self.models.policy.state_dict(),
            "wm_opt": self.wm_opt.state_dict(),
            "pol_opt": self.pol_opt.state_dict(),
            "wm_weights": self.wm_weights.__dict__,
            "pol_weights": self.pol_weights.__dict__,
            "torch_rng": torch.get_rng_state(),
            "boost_ended_at": self.boost_ended_at,
            "best_curve": self.best_curve,
            **({"policy_ema": self.policy_ema.state_dict()} if self.policy_ema is not None else {}),
        }

    def _restore(self, st: dict) -> None:
        try:
            self.models.world_model.load_state_dict(st["world_model"])
            self.models.policy.load_state_dict(st["policy"])
        except RuntimeError:
            sizes = {k: v for k, v in st["config"].items() if k in ("world_model", "policy")}
            raise SupertrackError(
                f"--resume: the networks in {self.out} are not of the sizes the settings now ask for (the run's: "
                + "; ".join(f"{k} {v['net']['layers']} x {v['net']['units']}" for k, v in sizes.items())
                + "); a resumed run keeps its network sizes") from None
        self.wm_opt.load_state_dict(st["wm_opt"])
        self.pol_opt.load_state_dict(st["pol_opt"])
        self.wm_weights = LossWeights(**st["wm_weights"])
        self.pol_weights = LossWeights(**st["pol_weights"])
        self.iteration = int(st["iteration"])
        self.samples_before = int(st["samples"])
        self.seconds_before = float(st["seconds"])
        torch.set_rng_state(st["torch_rng"])
        self.boost_ended_at = st.get("boost_ended_at")
        self.best_curve = float(st.get("best_curve", -math.inf))
        if self.policy_ema is not None:
            self.policy_ema.load_state_dict(st.get("policy_ema", st["policy"]))

    def _init_from(self, path: Path, parts: str) -> None:
        """Start ``parts`` of the networks (normalisers included) from the run or checkpoint at ``path``."""
        ckpt = path / checkpoint.CHECKPOINT if path.is_dir() else path
        if not ckpt.exists():
            raise SupertrackError(f"init_from={path}: no checkpoint there")
        st = checkpoint.load(ckpt)
        if st.get("character") != self.character.name:
            raise SupertrackError(f"init_from={path}: its networks are for character {st.get('character')!r}, this "
                                  f"run's is {self.character.name!r}")
        for part in INIT_PARTS[parts]:
            if part not in st:
                raise SupertrackError(f"init_from={path}: its checkpoint holds no {part.replace('_', ' ')}")
            try:
                getattr(self.models, part).load_state_dict(st[part])
            except RuntimeError:
                net = st["config"][part]["net"]
                raise SupertrackError(f"init_from={path}: its {part.replace('_', ' ')} is {net['layers']} x "
                                      f"{net['units']}, not the size this run asks for") from None
        self.progress(f"networks ({', '.join(INIT_PARTS[parts])}) from {ckpt}, iteration {st.get('iteration')}")

    @property
    def samples(self) -> int:
        return self.samples_before + self.collector.samples if hasattr(self, "collector") else self.samples_before

    @property
    def seconds(self) -> float:
        return self.seconds_before + (time.time() - self._t0 if hasattr(self, "_t0") else 0.0)

    def save(self) -> None:
        """Write the checkpoint, unless a network holds a non-finite number."""
        if not (checkpoint.all_finite(self.models.world_model) and checkpoint.all_finite(self.models.policy)):
            self.progress("not writing a checkpoint: the networks hold non-finite values")
            return
        self._keep_best()  # first, so that the checkpoint holds the best value it has just kept
        checkpoint.save_atomic(self.state_dict(), self.out / checkpoint.CHECKPOINT)

    def _keep_best(self) -> None:
        """Write ``best.pt`` (networks only, as a snapshot) when the training curve is above its
        value at the last one; the curve needs ``BEST_MIN_EPISODES`` episodes to count. A long run
        whose policy gets worse later keeps its best policy beside its last."""
        value = self.normalized_episode_length
        if len(self.recent_lengths) < BEST_MIN_EPISODES or not math.isfinite(value) or value <= self.best_curve:
            return
        self.best_curve = value
        checkpoint.save_atomic({**self._networks(), "minutes": self.seconds / 60.0,
                                "normalized_episode_length": value}, self.out / checkpoint.BEST)

    def _networks(self) -> dict:
        """The state without what only resuming needs (optimisers, random state)."""
        return checkpoint.networks(self.state_dict())

    def snapshot(self, minutes: float) -> Path:
        """Keep the networks as they are now in ``snapshots/<minutes>min.pt`` (a checkpoint that
        ``supertrack eval RUN --checkpoint`` takes; no optimiser state)."""
        return checkpoint.save_snapshot(self.out, self._networks(), minutes)

    # -- steps --------------------------------------------------------------------------------
    def _autocast(self):
        if self.cfg.bf16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _new_graph_step(self) -> None:
        """With CUDA graphs (compile_mode=reduce-overhead on a GPU), tell them a new step begins, so
        that the last step's graph outputs may be overwritten."""
        if self.cuda_graphs:
            torch.compiler.cudagraph_mark_step_begin()

    @staticmethod
    def _calibrate(weights: LossWeights, reference: dict, extra: dict | None = None) -> None:
        """Set the weights once, from reference terms (never from a non-finite batch: NaN weights
        would poison every later step)."""
        if not weights.calibrated and all(bool(torch.isfinite(v)) for v in reference.values()):
            weights.calibrate(reference)
            weights.weights.update(extra or {})

    def _apply(self, opt, params, weights: LossWeights, terms: dict, clip: float) -> float | None:
        """One optimiser step on the weighted terms; returns the gradient norm before clipping, or
        None (and no step) if the loss is not finite."""
        total = weights.total(terms, self.loss_scale)
        opt.zero_grad(set_to_none=True)
        if not torch.isfinite(total):
            return None
        total.backward()
        params = list(params)
        norm = torch.nn.utils.clip_grad_norm_(params, clip if clip > 0 else math.inf)
        opt.step()
        return float(norm)

    def world_model_step(self) -> dict[str, float]:
        c = self.cfg.world_model
        for _ in range(max(1, c.updates)):
            win = self.buffer.sample(c.batch, c.window).to(self.device)
            calibrating = not self.wm_weights.calibrated  # the references are computed once, not every step
            if calibrating and self.cfg.loss_weights == "reference":
                self._calibrate(self.wm_weights, world_model_reference_terms(win, self.dt))
            self._new_graph_step()
            with self._autocast():
                terms, _ = self.wm_loss(self.models.world_model, win, self.dt, self.wm_frame, self.wm_terms)
            if calibrating and self.cfg.loss_weights == "first_batch":
                self._calibrate(self.wm_weights, {k: v.detach() for k, v in terms.items()})
            norm = self._apply(self.wm_opt, self.models.world_model.net.parameters(), self.wm_weights, terms, 0.0)
            if norm is not None:
                self.diag["world_model/grad_norm"] = norm
        return self._record_terms("world_model", terms, norm is not None)

    def policy_lr_factor(self) -> float:
        """The policy's learning rate over ``policy.lr``: the boost's factor times the late one's
        (:func:`late_lr_factor`, on the run's clock)."""
        c = self.cfg.policy
        late = late_lr_factor(self.seconds / 60.0, c.lr_late, c.lr_late_after_min, c.lr_late_ramp_min)
        return self._boost_factor() * late

    def _boost_factor(self) -> float:
        """``lr_boost`` until the training curve first passes ``lr_boost_until``, then back to 1
        over ``lr_boost_ramp`` iterations."""
        c = self.cfg.policy
        if c.lr_boost == 1.0:
            return 1.0
        if self.boost_ended_at is None:
            if self.recent_lengths and self.normalized_episode_length >= c.lr_boost_until:
                self.boost_ended_at = self.iteration
            else:
                return c.lr_boost
        return linear_ramp(self.iteration, self.boost_ended_at, c.lr_boost_ramp, c.lr_boost, 1.0)

    def policy_step(self) -> dict[str, float]:
        c = self.cfg.policy
        wm = self.models.world_model
        win = self.buffer.sample(c.batch, c.window).to(self.device)
        calibrating = not self.pol_weights.calibrated  # the references are computed once, not every step
        if calibrating and self.cfg.loss_weights == "reference":
            pol = self.models.policy
            self._calibrate(self.pol_weights, policy_reference_terms(win, self.dt, c.sigma, pol.ground, pol.drift),
                            {"dead": c.survival_weight})
        factor = self.policy_lr_factor()
        self.pol_opt.set_lr(c.lr * factor)
        kept: list = []  # each frame's offsets, for the per-window gradient norms (frame scope only: retain_grad)
        wm.requires_grad_(False)
        try:
            self._new_graph_step()
            with self._autocast():
                k_rot, k_vel = joint_targets(self.character, win.kin)
                noise = policy_noise(k_vel, c.sigma) if self.window_scope else None  # a compiled window takes it whole
                terms = self.pol_rollout(self.models.policy, wm, win, k_rot, k_vel, self.dt, c.sigma, noise,
                                         self.pol_frame, self.pol_track, c.window_grad_cap, c.survival_weight > 0,
                                         None if self.window_scope else kept)
            if calibrating and self.cfg.loss_weights == "first_batch":
                first = {k: v.detach() for k, v in terms.items() if k in POLICY_TERMS + DRIFT_TERMS}
                self._calibrate(self.pol_weights, {**first, **regulariser_reference(c.sigma)},
                                {"dead": c.survival_weight})
            norm = self._apply(self.pol_opt, self.models.policy.net.parameters(), self.pol_weights, terms,
                               c.grad_clip)
        finally:
            wm.requires_grad_(True)
        if norm is not None:
            per_window = window_grad_norms(kept)
            self.diag.update({"policy/grad_norm": norm, "policy/lr_factor": factor})
            if per_window.numel():
                self.diag.update({"policy/window_grad_max": float(per_window.max()),
                                  "policy/window_grad_median": float(per_window.median())})
            if self.policy_ema is not None:
                decay = ema_decay(c.ema, self.iteration, c.ema_warmup)
                with torch.no_grad():  # one fused call over the tensors, as torch.optim.swa_utils' EMA does
                    torch._foreach_lerp_(list(self.policy_ema.parameters()), list(self.models.policy.parameters()),
                                         1.0 - decay)
        return self._record_terms("policy", terms, norm is not None)

    def diagnostics(self) -> dict[str, float]:
        """What tells the causes of slow learning apart, for the log: each optimiser's step factor,
        gradient norms before clipping (the policy's whole and per window, on its offsets), the world
        model's open-loop error on the newest windows, the age of the buffer's data, and the
        process's peak memory."""
        c = self.cfg.world_model
        out = {**self.diag, "world_model/step_factor": step_factor(self.wm_opt),
               "policy/step_factor": step_factor(self.pol_opt)}
        newest = max(4 * c.window, self.cfg.gym_steps_per_iteration * self.cfg.gym.characters * 4)
        if self.buffer.can_sample(c.window, newest=newest):
            win = self.buffer.sample(c.batch, c.window, newest=newest, generator=self.diag_gen).to(self.device)
            with torch.no_grad():  # eager: a no-grad call of the compiled frame would compile it again
                terms, _ = world_model_loss(self.models.world_model, win, self.dt)
            out["world_model/fresh_pos"] = float(terms["pos"])
            out["world_model/fresh_rot"] = float(terms["rot"])
        age = self.buffer.age(self.iteration)
        if age is not None:
            out["buffer/mean_age_it"], out["buffer/max_age_it"] = age
        if self.lags:
            out["gym/policy_lag_it"] = sum(self.lags) / len(self.lags)
        out.update(self.collector.stats())
        out["memory/max_rss_mb"] = max_rss_mb()
        return out

    def _record_terms(self, prefix: str, terms: dict, ok: bool) -> dict[str, float]:
        out = {f"{prefix}/{k}": float(v.detach()) for k, v in terms.items()}
        if not ok:
            self.bad_steps += 1
            self.progress(f"iteration {self.iteration}: non-finite {prefix} loss, update skipped "
                          f"({self.bad_steps} in a row)")
            if self.bad_steps >= self.cfg.max_bad_steps:
                raise SupertrackError(f"{self.bad_steps} non-finite losses in a row: stopping; the last good "
                                      f"checkpoint is in {self.out}")
        else:
            self.bad_steps = 0
        return out

    def collect(self, wait_s: float = 0.0) -> None:
        """Pull the gym's finished episodes into the buffer (waiting up to ``wait_s`` for one)."""
        for ep, keep in self.collector.drain(wait_s):
            self.recent_lengths.append(ep.length - 1)
            if ep.policy_version >= 0:
                self.lags.append(self.iteration - ep.policy_version)
            if keep and bool(torch.isfinite(ep.sim.pos).all()):  # a diverged episode teaches nothing
                self.buffer.add(ep, stamp=self.iteration)

    @property
    def normalized_episode_length(self) -> float:
        if not self.recent_lengths:
            return float("nan")
        return sum(self.recent_lengths) / len(self.recent_lengths) / (self.cfg.gym.max_frames or 512)

    # -- loop ---------------------------------------------------------------------------------
    def run(self, minutes: float | None = None, iterations: int | None = None) -> dict:
        """Train until the time or iteration budget (of this call) is spent, or Ctrl-C."""
        budget = Budget.start(minutes, iterations, self.iteration)
        self._t0 = budget.t0
        self.collector.start()
        try:
            logged = drive(self, budget, self.cfg.log_every_s, self.cfg.checkpoint_every_s, self.progress)
        finally:
            self.log.close()
        return {"iterations": self.iteration, "samples": self.samples,
                "normalized_episode_length": self.normalized_episode_length,
                "best_curve": self.best_curve if math.isfinite(self.best_curve) else None,
                "max_rss_mb": max_rss_mb(), **logged}

    def prepare(self, budget: Budget) -> None:
        """Gather ``min_buffer_frames`` (and one policy window) before the first update."""
        cfg = self.cfg
        self.progress(f"gathering {cfg.min_buffer_frames} frames before the first update...")
        while self.buffer.size < cfg.min_buffer_frames or not self.buffer.can_sample(cfg.policy.window):
            self.collector.feed()
            self.collect(wait_s=0.05)
            if time.time() > budget.deadline:
                break
        self.collector.throttled = cfg.gym_steps_per_iteration > 0

    def step(self) -> dict:
        """One iteration: collect -> world-model step -> policy step, then the gym's copy of the
        policy refreshed and, on its cadence, a snapshot."""
        cfg = self.cfg
        self.collector.feed()
        self.collect()
        terms = {**self.world_model_step(), **self.policy_step()}
        self.iteration += 1
        if self.iteration % max(1, cfg.policy_lag) == 0:
            self.collector.update_policy(self.models.policy, self.iteration)
        if self.snapshot_clock.due(self.seconds):  # the run's time, resumes included
            self.snapshot(self.seconds / 60.0)
        return terms

    def close(self) -> None:
        self.collector.stop()
        if self.gym is not None:
            self.gym.close()

    def write_log(self, terms: dict, budget: Budget) -> None:
        row = {"iteration": self.iteration, "samples": self.samples, "seconds": round(self.seconds, 1),
               "normalized_episode_length": self.normalized_episode_length, "buffer_frames": self.buffer.size,
               **terms, **self.diagnostics()}
        self.log.write(row, budget, {
            "wm": {k: v for k, v in terms.items() if k.startswith("world_model/")},
            "pol": {k: v for k, v in terms.items() if k.startswith("policy/")}})


def linear_ramp(t: float, start: float, length: float, before: float, after: float) -> float:
    """``before`` until ``start``, then a straight line to ``after`` over ``length`` (at once for 0),
    then ``after``."""
    if t <= start:
        return before
    done = 1.0 if length <= 0 else min(1.0, (t - start) / length)
    return before + (after - before) * done


def late_lr_factor(minutes: float, late: float, after_min: float, ramp_min: float) -> float:
    """1 until ``after_min`` minutes, then a straight line to ``late`` over ``ramp_min`` minutes
    (at once for 0), then ``late``."""
    return linear_ramp(minutes, after_min, ramp_min, 1.0, late)


def ema_decay(ema: float, iteration: int, warmup: bool) -> float:
    """The weight average's decay at ``iteration`` t (0 the first): ``ema``, or with ``warmup``
    ``min(ema, (1 + t) / (10 + t))``, which keeps the first iterations' average near the trained
    weights (0.1 at the first, 0.9 at the 81st, 0.995 from the 1,791st on for ``ema=0.995``)."""
    return min(ema, (1.0 + iteration) / (10.0 + iteration)) if warmup else ema


def max_rss_mb() -> float:
    """The process's peak resident memory so far, MB (Linux reports kB)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
