"""Tests of the training loop on the synthetic character: losses fall, resume is exact, checkpoints are atomic,
non-finite losses are skipped, and a short run() writes its run folder."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest
import torch

from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint
from supertrack.learn.config import TrainConfig, load_yaml, preset
from supertrack.learn.networks import NetConfig
from supertrack.learn.trainer import Trainer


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


def test_world_model_and_policy_losses_fall(character: Character, reference: Reference, tmp_path: Path):
    """Over 200 iterations on zero-policy data the world-model position loss and the policy's local position loss
    both fall: the mean of the last 20 iterations is below that of the first 20 (the policy's loss is noisy from
    one iteration to the next, so fewer iterations or a shorter mean make this a coin toss)."""
    tr = make_trainer(character, reference, tmp_path)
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
    iteration, and its gym starts with the trained policy."""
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
        # And it trains on from there.
        fill(back, 300)
        train(back, 1)
        assert back.iteration == 4
    finally:
        close(back)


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
