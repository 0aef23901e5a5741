"""Tests of the training loop on the synthetic character: losses fall, resume is exact, checkpoints are atomic,
non-finite losses are skipped, and a short run() writes its run folder."""

from __future__ import annotations

import copy
import json
import math
import statistics
from pathlib import Path

import pytest
import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint
from supertrack.learn.collector import Collector
from supertrack.learn.config import TrainConfig, apply_overrides, load_yaml, preset
from supertrack.learn.networks import NetConfig
from supertrack.learn.trainer import Trainer, ema_decay, late_lr_factor


def tiny_config(seed: int = 0) -> TrainConfig:
    """The cpu preset shrunk to run in seconds: 8 characters, 2 x 64 networks, small batches, no compile."""
    cfg = preset("cpu")
    cfg.gym.characters, cfg.gym.threads, cfg.gym.seed = 8, 1, seed
    cfg.world_model.batch, cfg.world_model.net = 16, NetConfig(2, 64)
    cfg.policy.batch, cfg.policy.window, cfg.policy.net = 8, 8, NetConfig(2, 64)
    cfg.buffer_frames, cfg.min_buffer_frames = 5000, 300
    cfg.compile, cfg.log_every_s, cfg.checkpoint_every_s = False, 1000.0, 1000.0
    cfg.seed, cfg.data = seed, ["<synthetic>"]
    return cfg


def make_trainer(character: Character, reference: Reference, out: Path, resume: bool = False,
                 cfg: TrainConfig | None = None, messages: list[str] | None = None) -> Trainer:
    """A Trainer on the synthetic character writing to ``out`` (messages collected, not printed)."""
    sink = messages if messages is not None else []
    return Trainer(cfg or tiny_config(), character, reference, out, resume=resume, progress=sink.append)


def close(trainer: Trainer) -> None:
    """Release what a Trainer built without run() holds open."""
    trainer.gym.close()
    trainer.log.close()


def fill(trainer: Trainer, frames: int = 600) -> None:
    """Run the gym with the zero policy until the buffer holds ``frames`` frames (no collector thread)."""
    while trainer.buffer.size < frames or not trainer.buffer.can_sample(trainer.cfg.policy.window):
        for ep in trainer.gym.step(steps=10):
            trainer.buffer.add(ep)


def train(trainer: Trainer, iterations: int) -> list[dict[str, float]]:
    """``iterations`` world-model and policy steps on the buffer as it is; the logged terms of each."""
    rows = []
    for _ in range(iterations):
        rows.append({**trainer.world_model_step(), **trainer.policy_step()})
        trainer.iteration += 1
    return rows


def state_equal(a, b) -> bool:
    """Nested state (dicts, lists, tensors, numbers) equal, tensors exactly."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(state_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(state_equal(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("predicts", ["acceleration", "velocity"])
def test_world_model_and_policy_losses_fall(character: Character, reference: Reference, tmp_path: Path,
                                            predicts: str):
    """Over 200 iterations on zero-policy data the world-model position loss and the policy's local position loss
    both fall: the mean of the last 20 iterations is below that of the first 20 (the policy's loss is noisy from
    one iteration to the next, so fewer iterations or a shorter mean make this a coin toss). For the paper's
    world model of accelerations and for one of next velocities (world_model.predicts)."""
    cfg = tiny_config()
    cfg.world_model.predicts = predicts
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    assert tr.models.world_model.predicts == predicts
    try:
        fill(tr)
        rows = train(tr, 200)
    finally:
        close(tr)
    for key in ("world_model/pos", "world_model/vel", "policy/lpos"):
        values = [r[key] for r in rows]
        assert all(v == v for v in values), key  # no NaN
        first, last = statistics.mean(values[:20]), statistics.mean(values[-20:])
        assert last < 0.95 * first, (key, first, last)
    assert tr.bad_steps == 0 and tr.wm_weights.calibrated and tr.pol_weights.calibrated


def test_resume_restores_weights_optimisers_loss_weights_and_iteration(character: Character, reference: Reference,
                                                                       tmp_path: Path):
    """A Trainer built with resume=True holds exactly the saved networks, optimiser states, loss weights and
    iteration, and its gym starts with the trained policy (its version the resumed iteration)."""
    tr = make_trainer(character, reference, tmp_path)
    try:
        fill(tr, 300)
        train(tr, 3)
        tr.save()
    finally:
        close(tr)
    back = make_trainer(character, reference, tmp_path, resume=True)
    try:
        assert back.iteration == tr.iteration == 3
        assert state_equal(back.models.world_model.state_dict(), tr.models.world_model.state_dict())
        assert state_equal(back.models.policy.state_dict(), tr.models.policy.state_dict())
        assert state_equal(back.wm_opt.state_dict(), tr.wm_opt.state_dict())
        assert state_equal(back.pol_opt.state_dict(), tr.pol_opt.state_dict())
        assert back.wm_weights == tr.wm_weights and back.pol_weights == tr.pol_weights
        assert back.wm_weights.calibrated and set(back.wm_weights.weights) == {"pos", "vel", "rot", "ang"}
        assert back.collector.policy is not None
        assert state_equal(back.collector.policy.state_dict(), tr.models.policy.state_dict())
        assert back.collector.policy_version == 3  # its episodes' lag counts from the resumed policy, not from 0
        # And it trains on from there.
        fill(back, 300)
        train(back, 1)
        assert back.iteration == 4
    finally:
        close(back)


def test_logging_does_not_change_what_a_run_learns(character: Character, reference: Reference, tmp_path: Path):
    """A run with an iteration budget (gym inline, as in the cpu preset) is reproducible to the bit, whether its
    log (whose diagnostics sample the buffer) comes every iteration or never: the log draws with a generator of
    its own, so the training steps see the same windows either way."""
    nets = []
    for every in (0.0, 1e9):
        cfg = tiny_config()
        cfg.log_every_s, cfg.gym.compile = every, False
        tr = make_trainer(character, reference, tmp_path / f"log{every:g}", cfg=cfg)
        tr.run(iterations=30)
        nets.append((snapshot(tr.models.world_model), snapshot(tr.models.policy)))
        rows = [json.loads(line) for line in (tmp_path / f"log{every:g}" / "metrics.jsonl").read_text().splitlines()]
        assert len(rows) >= (25 if every == 0 else 1)  # every iteration logged, or only the last
        assert "world_model/fresh_pos" in rows[-1]  # the diagnostics that sample the buffer ran
    assert state_equal(nets[0], nets[1])


def test_state_needs_grad_hands_every_frame_a_contiguous_state_that_requires_grad():
    """A window's first frame gets a recorded state (a strided slice, no grad): the wrapper hands the frame
    a contiguous copy of the same numbers that requires grad; a predicted state (grad) goes through as it
    is, and so does any state when autograd is off."""
    from supertrack.learn.trainer import state_needs_grad
    from supertrack.state import BodyState

    seen = []
    frame = state_needs_grad(lambda net, x, k: seen.append(x) or x, 1)
    window = BodyState(*(torch.randn(4, 5, 3, 3) for _ in range(2)), torch.randn(4, 5, 3, 4), torch.randn(4, 5, 3, 3))
    first = window[:, 0]
    assert not first.pos.is_contiguous()
    frame(None, first, None)
    given = seen[-1]
    for name in ("pos", "vel", "rot", "ang"):
        a, b = getattr(given, name), getattr(first, name)
        assert a.is_contiguous() and a.requires_grad and torch.equal(a.detach(), b)
    later = first.map(lambda t: t.clone().requires_grad_())
    frame(None, later, None)
    assert seen[-1] is later
    with torch.no_grad():
        frame(None, first, None)
    assert seen[-1] is first


def test_frame_scope_compiles_each_networks_frame_once(character: Character, reference: Reference, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch):
    """The default compile_scope=frame: each network's one-frame step is traced once (the first frame of a
    window, from a recorded state, takes the same graph as the rest: a recompile is an error here). Dynamo's
    eager backend stands in for inductor, so the test traces and guards as a run does but compiles nothing
    (the window test above checks inductor's numbers)."""
    compile_ = torch.compile
    monkeypatch.setattr(torch, "compile", lambda f, dynamic=None, mode=None: compile_(f, backend="eager",
                                                                                   dynamic=dynamic))
    cfg = tiny_config()
    cfg.compile = True
    torch._dynamo.reset()
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    try:
        fill(tr)
        with torch._dynamo.config.patch(error_on_recompile=True):
            rows = train(tr, 3)
        assert all(math.isfinite(v) for row in rows for v in row.values())
    finally:
        close(tr)
        torch._dynamo.reset()


def test_window_scope_compiles_each_rollout_whole_to_the_eager_losses(character: Character, reference: Reference,
                                                                     tmp_path: Path):
    """compile_scope=window: the trainer's world-model loss and policy rollout are each one compiled function
    that gives the eager functions' terms and gradients (to float rounding) on the same window and noise,
    and its training steps run; compile_mode is passed to torch.compile (checked by name)."""
    from supertrack.character.reference import joint_targets
    from supertrack.learn.losses import policy_frame, policy_noise, policy_rollout, tracking_terms, world_model_loss

    cfg = tiny_config()
    cfg.compile, cfg.compile_scope, cfg.gym.compile = True, "window", False
    cfg.policy.window = cfg.world_model.window = 3  # short windows: each compiles unrolled, forward and backward
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    try:
        assert tr.window_scope and tr.wm_loss is not world_model_loss and tr.pol_rollout is not policy_rollout
        fill(tr)
        wm, pol = tr.models.world_model, tr.models.policy
        win = tr.buffer.sample(16, cfg.world_model.window)
        grads = []
        for loss in (tr.wm_loss, world_model_loss):
            wm.zero_grad(set_to_none=True)
            terms, _ = loss(wm, win, tr.dt)
            sum(terms.values()).backward()
            grads.append((terms, [p.grad.clone() for p in wm.parameters()]))
        (compiled, g_c), (eager, g_e) = grads
        assert all(torch.allclose(compiled[k], eager[k], rtol=1e-4, atol=1e-6) for k in eager)
        assert all(torch.allclose(a, b, rtol=1e-3, atol=1e-6) for a, b in zip(g_c, g_e, strict=True))
        win = tr.buffer.sample(8, cfg.policy.window)
        k_rot, k_vel = joint_targets(character, win.kin)
        noise = policy_noise(k_vel, cfg.policy.sigma)
        wm.requires_grad_(False)
        grads = []
        for rollout in (tr.pol_rollout, policy_rollout):
            pol.zero_grad(set_to_none=True)
            terms = rollout(pol, wm, win, k_rot, k_vel, tr.dt, cfg.policy.sigma, noise, policy_frame, tracking_terms)
            sum(terms.values()).backward()
            grads.append((terms, [p.grad.clone() for p in pol.parameters() if p.grad is not None]))
        wm.requires_grad_(True)
        (compiled, g_c), (eager, g_e) = grads
        assert compiled.keys() == eager.keys()
        assert all(torch.allclose(compiled[k], eager[k], rtol=1e-4, atol=1e-6) for k in eager)
        assert len(g_c) == len(g_e) > 0
        assert all(torch.allclose(a, b, rtol=1e-3, atol=1e-6) for a, b in zip(g_c, g_e, strict=True))
        rows = train(tr, 2)
        assert all(math.isfinite(v) for row in rows for v in row.values())
    finally:
        close(tr)
    for bad, message in ((("compile_scope", "graph"), "compile_scope='graph': one of"),
                         (("compile_mode", "fast"), "compile_mode='fast': one of")):
        cfg = tiny_config()
        setattr(cfg, *bad)
        with pytest.raises(SupertrackError, match=message):
            make_trainer(character, reference, tmp_path / "bad", cfg=cfg)


def test_resume_without_a_checkpoint_is_an_error(character: Character, reference: Reference, tmp_path: Path):
    """resume=True on a folder without checkpoint.pt raises SupertrackError."""
    with pytest.raises(SupertrackError, match="no checkpoint"):
        make_trainer(character, reference, tmp_path, resume=True)


def test_checkpoint_is_written_atomically(character: Character, reference: Reference, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch):
    """save() leaves checkpoint.pt and no .tmp file; if torch.save fails half-way, the previous checkpoint is
    still whole and loadable."""
    tr = make_trainer(character, reference, tmp_path)
    try:
        tr.iteration = 1
        tr.save()
        path = tmp_path / checkpoint.CHECKPOINT
        assert path.exists() and not list(tmp_path.glob("*.tmp"))
        good = checkpoint.load(path)
        assert good["iteration"] == 1

        def broken_save(obj, f, *args, **kwargs):
            f.write(b"PK\x03\x04 half a checkpoint")
            raise OSError("disk full")

        tr.iteration = 2
        with torch.no_grad():
            next(tr.models.policy.parameters()).add_(1.0)
        monkeypatch.setattr(torch, "save", broken_save)
        with pytest.raises(OSError, match="disk full"):
            tr.save()
        monkeypatch.undo()
        still = checkpoint.load(path)
        assert still["iteration"] == 1 and state_equal(still["policy"], good["policy"])
        # The next good save replaces it and leaves no temporary file behind.
        tr.save()
        assert checkpoint.load(path)["iteration"] == 2 and not list(tmp_path.glob("*.tmp"))
    finally:
        close(tr)


def test_non_finite_losses_skip_updates_then_stop_the_run(character: Character, reference: Reference,
                                                          tmp_path: Path):
    """A non-finite loss leaves the parameters untouched; max_bad_steps of them in a row raise SupertrackError."""
    cfg = tiny_config()
    cfg.max_bad_steps = 3
    messages: list[str] = []
    tr = make_trainer(character, reference, tmp_path, cfg=cfg, messages=messages)
    try:
        fill(tr, 300)
        train(tr, 1)  # calibrates the loss weights on good data
        good_sim = tr.buffer.sim.clone()
        wm, pol = snapshot(tr.models.world_model), snapshot(tr.models.policy)
        tr.buffer.sim[: tr.buffer.size, :, 0] = float("nan")
        tr.world_model_step()
        tr.policy_step()
        assert tr.bad_steps == 2 and any("non-finite" in m for m in messages)
        assert state_equal(snapshot(tr.models.world_model), wm) and state_equal(snapshot(tr.models.policy), pol)
        with pytest.raises(SupertrackError, match="non-finite"):
            tr.world_model_step()
        assert state_equal(snapshot(tr.models.world_model), wm)
        # A good step in between resets the count.
        tr.bad_steps = 0
        tr.buffer.sim.copy_(good_sim)
        tr.world_model_step()
        assert tr.bad_steps == 0 and not state_equal(snapshot(tr.models.world_model), wm)
    finally:
        close(tr)


def test_non_finite_first_batch_does_not_poison_the_loss_weights(character: Character, reference: Reference,
                                                                  tmp_path: Path):
    """If the very first batch is non-finite, the update is skipped and the loss weights are calibrated later,
    on the first finite batch, so training goes on."""
    tr = make_trainer(character, reference, tmp_path)
    try:
        fill(tr, 300)
        good_sim = tr.buffer.sim.clone()
        tr.buffer.sim[: tr.buffer.size, :, 0] = float("nan")
        tr.world_model_step()
        tr.policy_step()
        assert tr.bad_steps == 2
        tr.buffer.sim.copy_(good_sim)
        train(tr, 1)
        assert tr.bad_steps == 0
        for w in (tr.wm_weights, tr.pol_weights):
            assert w.calibrated and all(v == v and v < float("inf") for v in w.weights.values())
    finally:
        close(tr)


def test_no_checkpoint_is_written_from_non_finite_networks(character: Character, reference: Reference,
                                                           tmp_path: Path):
    """save() writes nothing (and says so) when a network parameter is NaN."""
    messages: list[str] = []
    tr = make_trainer(character, reference, tmp_path, messages=messages)
    try:
        with torch.no_grad():
            next(tr.models.world_model.parameters())[0, 0] = float("nan")
        tr.save()
        assert not (tmp_path / checkpoint.CHECKPOINT).exists()
        assert any("not writing a checkpoint" in m for m in messages)
    finally:
        close(tr)


def test_run_with_the_collector_thread_writes_the_run_folder(character: Character, reference: Reference,
                                                             tmp_path: Path):
    """run(iterations=5) gathers data on the gym thread, trains 5 iterations and leaves config.yaml, character.xml,
    metrics.jsonl (JSON lines) and checkpoint.pt in the run folder."""
    cfg = tiny_config()
    cfg.gym_inline, cfg.learner_threads = False, 1  # the gym on its own thread (the cpu preset's is inline)
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    result = tr.run(iterations=5)
    assert result["iterations"] == 5 and result["samples"] > 0
    assert not tr.collector._thread.is_alive()
    assert load_yaml(tmp_path / "config.yaml") == cfg
    assert (tmp_path / "character.xml").read_text() == character.mjcf
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows and rows[-1]["iteration"] == 5 and "world_model/pos" in rows[-1] and "policy/lpos" in rows[-1]
    state = checkpoint.load(tmp_path / checkpoint.CHECKPOINT)
    assert state["iteration"] == 5 and state["samples"] == result["samples"]
    assert tr.collector.policy_version == 5


def test_run_with_the_gym_inline_takes_its_steps_between_updates(character: Character, reference: Reference,
                                                                 tmp_path: Path):
    """gym_inline=true starts no gym thread: the gym takes gym_steps_per_iteration steps per iteration in the
    learner's thread (after gathering the first frames the same way); an inline gym that would free-run is refused."""
    cfg = tiny_config()
    cfg.gym_inline, cfg.learner_threads = True, 2
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    result = tr.run(iterations=6)
    assert result["iterations"] == 6 and tr.collector.policy_version == 6
    assert not tr.collector._thread.is_alive() and tr.collector._thread.ident is None  # never started
    gathered = result["samples"] - 6 * cfg.gym_steps_per_iteration * cfg.gym.characters
    assert gathered >= cfg.min_buffer_frames and gathered % (cfg.gym_steps_per_iteration * cfg.gym.characters) == 0
    bad = tiny_config()
    apply_overrides(bad, ["gym_inline=true", "gym_steps_per_iteration=0"])
    with pytest.raises(SupertrackError, match="gym_inline"):
        make_trainer(character, reference, tmp_path / "bad", cfg=bad)


def test_loss_weights_do_not_depend_on_the_networks_initial_outputs(character: Character, reference: Reference,
                                                                    tmp_path: Path):
    """The weights come from model-free references of the first batch: the same with the policy's last layer at
    x1 or x0.01 of its default initialisation, and with another seed for the networks; the policy with x0.01 starts
    near plain PD (mean offset component below 0.03: alpha x 0.03 is 3.6 degrees)."""
    weights = []
    for scale, net_seed in ((1.0, 0), (0.01, 0), (0.01, 5)):
        cfg = tiny_config()
        cfg.policy.init_scale = scale
        torch.manual_seed(net_seed)
        tr = Trainer(cfg, character, reference, tmp_path / f"{scale}_{net_seed}", progress=lambda m: None)
        try:
            fill(tr)
            if scale == 0.01:
                win = tr.buffer.sample(64, 2)
                with torch.no_grad():
                    o = tr.models.policy(win.sim[:, 0], win.kin[:, 1])
                assert float(o.abs().mean()) < 0.03
            tr.buffer.gen.manual_seed(0)
            torch.manual_seed(0)
            train(tr, 1)
            weights.append((dict(tr.wm_weights.weights), dict(tr.pol_weights.weights)))
        finally:
            close(tr)
    for wm, pol in weights[1:]:
        assert wm == pytest.approx(weights[0][0]) and pol == pytest.approx(weights[0][1])
    assert weights[0][1]["lreg"] == pytest.approx(0.01 / 0.03)


def test_policy_learning_rate_boost_lasts_until_the_curve_passes_its_mark(character: Character,
                                                                          reference: Reference, tmp_path: Path):
    """lr_boost x4 until the training curve first reaches lr_boost_until, then a linear ramp back to x1 over
    lr_boost_ramp iterations; the optimiser gets lr x factor at each policy step."""
    cfg = tiny_config()
    cfg.policy.lr_boost, cfg.policy.lr_boost_until, cfg.policy.lr_boost_ramp = 4.0, 0.5, 10
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    try:
        fill(tr)
        tr.recent_lengths.extend([10] * 5)  # a low curve
        train(tr, 1)
        assert tr.policy_lr_factor() == 4.0 and tr.pol_opt.param_groups[0]["lr"] == pytest.approx(4 * cfg.policy.lr)
        tr.recent_lengths.extend([512] * 200)  # the curve passes the mark at iteration 1
        assert tr.policy_lr_factor() == 4.0 and tr.boost_ended_at == 1
        tr.iteration = 6
        assert tr.policy_lr_factor() == pytest.approx(2.5)
        tr.recent_lengths.extend([10] * 200)  # falling back does not bring the boost back
        tr.iteration = 11
        assert tr.policy_lr_factor() == 1.0
        tr.iteration = 20
        assert tr.policy_lr_factor() == 1.0
    finally:
        close(tr)


@pytest.mark.parametrize("minutes, factor", [(0.0, 1.0), (15.0, 1.0), (16.0, 0.86), (17.5, 0.65), (20.0, 0.3),
                                             (90.0, 0.3)])
def test_late_learning_rate_is_a_ramp_on_the_runs_clock(minutes: float, factor: float):
    """x1 until lr_late_after_min (15), a straight line to lr_late (0.3) over lr_late_ramp_min (5), then held:
    at 16 minutes 1 - 0.7 / 5 = 0.86, at 17.5 1 - 0.7 / 2 = 0.65."""
    assert late_lr_factor(minutes, 0.3, 15.0, 5.0) == pytest.approx(factor)


def test_late_learning_rate_without_a_ramp_and_off():
    assert late_lr_factor(15.01, 0.5, 15.0, 0.0) == 0.5 and late_lr_factor(14.99, 0.5, 15.0, 0.0) == 1.0
    assert late_lr_factor(100.0, 1.0, 0.0, 5.0) == 1.0


def test_late_learning_rate_reaches_the_optimiser_and_multiplies_the_boost(character: Character,
                                                                         reference: Reference, tmp_path: Path):
    """The late factor reads the run's clock, resumed minutes included (seconds_before), and multiplies
    lr_boost's factor; the optimiser gets lr x both at the next policy step."""
    cfg = tiny_config()
    cfg.policy.lr_boost, cfg.policy.lr_boost_until = 4.0, 2.0  # a mark the curve never passes: x4 throughout
    cfg.policy.lr_late, cfg.policy.lr_late_after_min, cfg.policy.lr_late_ramp_min = 0.5, 1.0, 0.0
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    try:
        fill(tr)
        train(tr, 1)
        assert tr.pol_opt.param_groups[0]["lr"] == pytest.approx(4 * cfg.policy.lr)
        tr.seconds_before = 61.0  # as if resumed from a run of 61 s
        train(tr, 1)
        assert tr.policy_lr_factor() == pytest.approx(2.0)
        assert tr.pol_opt.param_groups[0]["lr"] == pytest.approx(2 * cfg.policy.lr)
    finally:
        close(tr)


@pytest.mark.parametrize("ema, warmup, kept", [(0.5, False, 0.5), (0.995, True, 0.1)])
def test_policy_weight_average_is_kept_saved_and_restored(character: Character, reference: Reference,
                                                          tmp_path: Path, ema: float, warmup: bool, kept: float):
    """With policy.ema, an average of the policy's weights follows the trained ones (e_t = d e + (1 - d) p:
    d = ema, or with policy.ema_warmup 0.1 at the first update), is saved in the checkpoint and restored on
    resume; without it the checkpoint holds none."""
    cfg = tiny_config()
    cfg.policy.ema, cfg.policy.ema_warmup = ema, warmup
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    try:
        fill(tr)
        start = snapshot(tr.models.policy)
        train(tr, 1)
        after = snapshot(tr.models.policy)
        w = "net.0.weight"
        assert torch.allclose(tr.policy_ema.state_dict()[w], kept * start[w] + (1 - kept) * after[w], atol=1e-7)
        tr.save()
    finally:
        close(tr)
    state = checkpoint.load(tmp_path / checkpoint.CHECKPOINT)
    assert state_equal(state["policy_ema"], tr.policy_ema.state_dict())
    back = make_trainer(character, reference, tmp_path, resume=True, cfg=cfg)
    try:
        assert state_equal(back.policy_ema.state_dict(), tr.policy_ema.state_dict())
    finally:
        close(back)
    off = tiny_config()
    off.policy.ema = 0.0  # the cpu preset keeps an average (0.995); 0 turns it off
    plain = make_trainer(character, reference, tmp_path / "plain", cfg=off)
    try:
        assert plain.policy_ema is None and "policy_ema" not in plain.state_dict()
    finally:
        close(plain)


def test_the_weight_averages_decay_warms_up_as_min_ema_and_1_plus_t_over_10_plus_t():
    """policy.ema_warmup: the decay at iteration t (0 the first) is min(ema, (1 + t) / (10 + t)), reaching
    0.995 at t = 1,790; without the warm-up it is ema from the first."""
    assert [ema_decay(0.995, t, True) for t in (0, 80, 1789, 1790, 5000)] == pytest.approx(
        [0.1, 0.9, 1790 / 1799, 0.995, 0.995])
    assert ema_decay(0.995, 0, False) == 0.995


def test_the_weight_average_does_not_change_what_a_run_learns(character: Character, reference: Reference,
                                                              tmp_path: Path):
    """The same 30 iterations with and without policy.ema train the same networks to the bit: the average only
    follows the trained weights, so one run evaluated both ways (``eval --raw-policy``) compares the two."""
    nets = []
    for ema in (0.0, 0.995):
        cfg = tiny_config()
        cfg.policy.ema, cfg.log_every_s = ema, 1e9
        tr = make_trainer(character, reference, tmp_path / f"ema{ema:g}", cfg=cfg)
        tr.run(iterations=30)
        nets.append((snapshot(tr.models.world_model), snapshot(tr.models.policy)))
    assert state_equal(nets[0], nets[1])
    assert not state_equal(snapshot(tr.policy_ema), nets[1][1])  # the average is not the trained weights


def test_diagnostics_say_what_tells_the_causes_apart(character: Character, reference: Reference, tmp_path: Path):
    """After a few iterations the diagnostics hold finite step factors (1 for Adam, RAdam's rectification for
    RAdam), gradient norms before clipping, per-window gradient norms (max >= median), the world model's error on
    the newest windows and the buffer's age."""
    for name in ("adam", "radam"):
        cfg = tiny_config()
        cfg.world_model.optimizer = cfg.policy.optimizer = name
        tr = make_trainer(character, reference, tmp_path / name, cfg=cfg)
        try:
            fill(tr)
            train(tr, 3)
            d = tr.diagnostics()
        finally:
            close(tr)
        keys = ("world_model/step_factor", "policy/step_factor", "world_model/grad_norm", "policy/grad_norm",
                "policy/window_grad_max", "policy/window_grad_median", "world_model/fresh_pos",
                "buffer/mean_age_it", "buffer/max_age_it")
        assert all(k in d and d[k] == d[k] for k in keys), d
        assert d["policy/window_grad_max"] >= d["policy/window_grad_median"] > 0
        assert d["buffer/max_age_it"] == 3.0  # filled at iteration 0, read at iteration 3
        if name == "adam":
            assert d["policy/step_factor"] == 1.0
        else:
            assert d["policy/step_factor"] == 0.0  # RAdam's 4th step is still un-adapted


def test_snapshots_every_few_seconds_of_a_run(character: Character, reference: Reference, tmp_path: Path):
    """With snapshot_every_s, run() keeps the networks in snapshots/<minutes>min.pt, each with its minutes, and
    metrics.jsonl rows carry the diagnostics."""
    cfg = tiny_config()
    cfg.snapshot_every_s, cfg.log_every_s = 0.5, 0.5
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    tr.run(iterations=30)
    snaps = sorted((tmp_path / "snapshots").glob("*.pt"))
    assert snaps, "no snapshot written"
    minutes = [float(checkpoint.load(p)["minutes"]) for p in snaps]
    assert minutes == sorted(minutes) and minutes[0] >= 0.5 / 60
    st = checkpoint.load(snaps[0])
    assert {"policy", "world_model", "iteration", "config"} <= set(st) and "pol_opt" not in st
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert "policy/grad_norm" in rows[-1] and "buffer/mean_age_it" in rows[-1]
    assert rows[-1]["memory/max_rss_mb"] > 50


def test_best_checkpoint_follows_the_training_curve(character: Character, reference: Reference, tmp_path: Path):
    """Each checkpoint also keeps best.pt (networks only) when the training curve is above its value at the
    last best.pt, once the curve holds 64 episodes; a resumed run remembers that value."""
    tr = make_trainer(character, reference, tmp_path)
    best = tmp_path / checkpoint.BEST
    tr.recent_lengths.extend([100] * 63)
    tr.save()
    assert not best.exists()
    tr.recent_lengths.append(100)
    tr.save()
    kept = checkpoint.load(best)
    assert kept["normalized_episode_length"] == pytest.approx(100 / 512) and "pol_opt" not in kept
    assert state_equal(kept["policy"], tr.models.policy.state_dict())
    tr.recent_lengths.extend([10] * 200)  # worse: best.pt stays
    tr.save()
    assert checkpoint.load(best)["normalized_episode_length"] == pytest.approx(100 / 512)
    tr.recent_lengths.extend([300] * 200)
    tr.save()
    assert checkpoint.load(best)["normalized_episode_length"] == pytest.approx(300 / 512)
    close(tr)
    again = make_trainer(character, reference, tmp_path, resume=True)
    assert again.best_curve == pytest.approx(300 / 512)
    close(again)


def test_a_short_training_run_learns_to_track_better_than_plain_pd(character: Character, reference: Reference,
                                                                   tmp_path: Path):
    """Learning, not only falling losses: after 300 iterations on the synthetic character, the policy's tracking
    loss (the six weighted local terms, no exploration noise, through the trained world model) on windows held
    back from training is clearly below that of the zero policy (plain PD) on the same windows and world model
    (by 13% on this seed; the gap grows slowly on the synthetic walk: 16% after 500 iterations)."""
    from supertrack.character.reference import joint_targets
    from supertrack.learn.buffer import Buffer
    from supertrack.learn.losses import POLICY_TERMS, policy_rollout

    cfg = tiny_config()
    cfg.policy.window, cfg.policy.lr = 16, 1e-3
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    held = Buffer(5000, character.num_bodies, character.num_joints, seed=123)
    try:
        fill(tr, 2000)
        while held.size < 1500 or not held.can_sample(16):
            for ep in tr.gym.step(steps=10):
                held.add(ep)
        for i in range(300):
            train(tr, 1)
            if i % 25 == 24:  # fresh data from the current policy, as the gym thread would gather
                with torch.no_grad():
                    for ep in tr.gym.step(tr.models.policy, steps=8):
                        tr.buffer.add(ep)
        win = held.sample(256, 16)

        def tracking(policy) -> float:
            torch.manual_seed(0)
            with torch.no_grad():
                terms = policy_rollout(policy, tr.models.world_model, win, *joint_targets(character, win.kin),
                                       tr.dt, 0.0)
            return sum(tr.pol_weights.weights[k] * float(terms[k]) for k in POLICY_TERMS)

        zero = copy.deepcopy(tr.models.policy)
        with torch.no_grad():
            zero.net[-1].weight.zero_()
            zero.net[-1].bias.zero_()
        trained, plain = tracking(tr.models.policy), tracking(zero)
    finally:
        close(tr)
    assert trained < 0.92 * plain, (trained, plain)  # measured: 0.87 x plain (6.13 against 7.02)


def test_first_batch_loss_weights_and_bad_settings(character: Character, reference: Reference, tmp_path: Path):
    """loss_weights=first_batch weighs each main term 1 on the networks' first losses (regularisers still at noise
    size); an unknown loss_weights, optimizer, EMA decay, world-model output or target kind is one clear error."""
    cfg = tiny_config()
    cfg.loss_weights = "first_batch"
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    try:
        fill(tr)
        rows = train(tr, 1)
    finally:
        close(tr)
    for key, w in (("world_model/pos", tr.wm_weights), ("policy/lpos", tr.pol_weights)):
        assert w.weights[key.split("/")[1]] * rows[0][key] == pytest.approx(1.0, rel=1e-5)
    assert tr.pol_weights.weights["lreg"] == pytest.approx(0.01 / 0.03)
    for key, value, match in (("loss_weights", "last", "loss_weights"), ("policy.optimizer", "sgd", "optimizer"),
                              ("policy.ema", "1.5", "ema"), ("policy.lr_late", "0", r"policy.lr_late=0.0 must"),
                              ("policy.lr_late_ramp_min", "-1", "lr_late_ramp_min=-1.0"),
                              ("world_model.predicts", "position", r"world_model.predicts='position': one of"),
                              ("gym.targets", "relative", r"gym.targets='relative': one of")):
        bad = tiny_config()
        apply_overrides(bad, [f"{key}={value}"])
        with pytest.raises(SupertrackError, match=match):
            make_trainer(character, reference, tmp_path / key, cfg=bad)


@pytest.mark.parametrize("lag", [1, 3])
def test_the_gyms_policy_is_at_most_policy_lag_updates_old(character: Character, reference: Reference,
                                                          tmp_path: Path, lag: int):
    """policy_lag=N: whenever the gym acts, its policy is the learner's of an update at most N - 1 behind the
    learner (so at most N updates old once the learner steps), with the weights of that update."""
    cfg = tiny_config()
    cfg.gym_inline, cfg.policy_lag = True, lag
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    learner_at: dict[int, float] = {}  # the learner's weights (a fingerprint) after each update
    seen: list[tuple[int, int, float]] = []  # (learner's update, gym policy's version, its fingerprint) per act

    def fingerprint(policy) -> float:
        return float(sum(p.detach().double().sum() for p in policy.parameters()))

    act, update = tr.collector.act, tr.collector.update_policy

    def spy_act(sim, kin_next):
        if tr.collector.policy is not None:
            seen.append((tr.iteration, tr.collector.policy_version, fingerprint(tr.collector.policy)))
        return act(sim, kin_next)

    def spy_update(policy, version):
        learner_at[version] = fingerprint(policy)
        update(policy, version)

    tr.collector.act, tr.collector.update_policy = spy_act, spy_update
    learner_at[0] = fingerprint(tr.models.policy)
    tr.run(iterations=10)
    acted = [(i, v, f) for i, v, f in seen if i > 0]
    assert acted and all(0 <= i - v <= lag - 1 for i, v, _ in acted)
    assert max(i - v for i, v, _ in acted) == lag - 1  # not fresher than asked either
    assert all(f == pytest.approx(learner_at[v], rel=0, abs=1e-9) for _, v, f in seen)


def test_keep_fraction_keeps_that_share_of_episodes(character: Character, reference: Reference, tmp_path: Path):
    """keep_fraction=0.3: about 30% of the gathered episodes go into the buffer (the rest still count in the
    training curve), drawn from the collector's own generator."""
    draws = Collector(None, None, sigma=0.1, keep_fraction=0.3, seed=0)
    share = statistics.mean(draws._keep() for _ in range(5000))
    assert share == pytest.approx(0.3, abs=0.02)  # 3 binomial standard deviations
    assert all(Collector(None, None, sigma=0.1, seed=0)._keep() for _ in range(100))  # the default keeps all
    cfg = tiny_config()
    cfg.keep_fraction = 0.3
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    drained: list[bool] = []
    drain = tr.collector.drain
    tr.collector.drain = lambda wait_s=0.0: [(ep, kept) for ep, kept in drain(wait_s) if drained.append(kept) or True]
    tr.run(iterations=20)
    assert len(drained) >= 40 and tr.buffer.episodes_added == sum(drained)
    assert 0.1 < sum(drained) / len(drained) < 0.5
    assert len(tr.recent_lengths) == min(len(drained), tr.recent_lengths.maxlen or len(drained))


def test_absolute_targets_reach_the_policy_and_train(character: Character, reference: Reference, tmp_path: Path):
    """gym.targets=absolute (saved in config.yaml) makes the learner's policy, and the gym's copy, one of absolute
    targets; a short run trains with finite losses, and the networks built from the saved config (as eval does)
    are of the same kind."""
    from supertrack.learn.trainer import build_models, empty_stats

    cfg = tiny_config()
    cfg.gym.targets = "absolute"
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    assert tr.models.policy.absolute
    tr.run(iterations=3)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert all(math.isfinite(rows[-1][k]) for k in ("world_model/pos", "policy/lpos"))
    assert tr.collector.policy.absolute
    assert build_models(load_yaml(tmp_path / "config.yaml"), character, empty_stats(character)).policy.absolute


def test_loss_scale_multiplies_the_terms_in_the_step(character: Character, reference: Reference, tmp_path: Path):
    """loss_scale (--set loss_scale.lvel=5) reaches the optimiser step: with every policy term scaled to 0 the
    policy's weights do not move while the world model's do (and the logged terms stay the raw ones)."""
    cfg = tiny_config()
    for name in ("lpos", "lvel", "lrot", "lang", "hei", "up", "lreg", "sreg"):
        setattr(cfg.loss_scale, name, 0.0)
    apply_overrides(cfg, ["loss_scale.pos=2"])
    assert cfg.loss_scale.pos == 2.0
    tr = make_trainer(character, reference, tmp_path, cfg=cfg)
    try:
        fill(tr)
        pol, wm = snapshot(tr.models.policy), snapshot(tr.models.world_model)
        rows = train(tr, 3)
    finally:
        close(tr)
    assert all(torch.equal(v, tr.models.policy.state_dict()[k]) for k, v in pol.items())
    assert not all(torch.equal(v, tr.models.world_model.state_dict()[k]) for k, v in wm.items())
    assert rows[-1]["policy/lpos"] > 0


def test_init_from_starts_the_networks_of_another_run_and_freeze_keeps_the_body(character: Character,
                                                                                reference: Reference, tmp_path: Path):
    """init_from=RUN (train --init-from) starts both networks, normalisers included, from RUN's checkpoint, and the
    gym acts with that policy from the start; freeze=policy-body trains only the policy's last layer;
    init_parts=world_model takes the world model alone; another network size or character is a clear error."""
    src = make_trainer(character, reference, tmp_path / "src")
    try:
        fill(src)
        train(src, 3)
        src.save()
    finally:
        close(src)
    cfg = tiny_config(seed=1)
    cfg.init_from, cfg.freeze = str(tmp_path / "src"), "policy-body"
    tr = make_trainer(character, reference, tmp_path / "dst", cfg=cfg)
    try:
        for part in ("world_model", "policy"):
            assert state_equal(snapshot(getattr(tr.models, part)), snapshot(getattr(src.models, part))), part
        assert tr.collector.policy is not None
        assert state_equal(snapshot(tr.collector.policy), snapshot(src.models.policy))
        assert tr.iteration == 0 and not tr.wm_weights.calibrated  # a new run: new optimisers, new weights
        body = [m for m in tr.models.policy.net if isinstance(m, torch.nn.Linear)]
        before = [snapshot(m) for m in body]
        fill(tr)
        train(tr, 3)
        assert all(state_equal(snapshot(m), b) for m, b in zip(body[:-1], before[:-1], strict=True))
        assert not state_equal(snapshot(body[-1]), before[-1])
    finally:
        close(tr)
    cfg = tiny_config(seed=1)
    cfg.init_from, cfg.init_parts = str(tmp_path / "src" / checkpoint.CHECKPOINT), "world_model"
    wm_only = make_trainer(character, reference, tmp_path / "wm", cfg=cfg)
    close(wm_only)
    assert state_equal(snapshot(wm_only.models.world_model), snapshot(src.models.world_model))
    assert not state_equal(snapshot(wm_only.models.policy), snapshot(src.models.policy))
    assert wm_only.collector.policy is None  # a new policy: the gym starts with plain PD, as any new run
    bigger = tiny_config()
    bigger.init_from, bigger.world_model.net = str(tmp_path / "src"), NetConfig(2, 32)
    with pytest.raises(SupertrackError, match=r"its world model is 2 x 64, not the size this run asks for"):
        make_trainer(character, reference, tmp_path / "big", cfg=bigger)
    nowhere = tiny_config()
    nowhere.init_from = str(tmp_path / "nothing")
    with pytest.raises(SupertrackError, match="no checkpoint there"):
        make_trainer(character, reference, tmp_path / "none", cfg=nowhere)
