"""The PPO baseline's set-up (Table 3 as rsl_rl is configured) and a short run on the synthetic character."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml
from tensordict import TensorDict

from supertrack.baseline.config import PPOConfig, from_dict, is_ppo
from supertrack.baseline.ppo import KeptStorage, PPOTrainer, build_policy, copy_actor_into
from supertrack.character.character import Character
from supertrack.character.reference import Reference
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint
from supertrack.learn.config import to_dict
from supertrack.learn.features import DRIFT_FEATURES, fit_stats, root_drift
from supertrack.math.targets import mask_hinges
from supertrack.sim.step import GymConfig


def tiny_config(seed: int = 0) -> PPOConfig:
    """8 characters x 16 steps an update, minibatch 64, one thread, no compile, a log row every iteration."""
    cfg = PPOConfig(data=["<synthetic>"], seed=seed)
    cfg.gym = GymConfig(characters=8, threads=1, compile=False, seed=seed)
    cfg.samples_per_update, cfg.batch, cfg.threads = 128, 64, 1
    cfg.calibration_steps, cfg.log_every_s, cfg.checkpoint_every_s = 20, 0.0, 1000.0
    return cfg


def test_table3_settings_reach_rsl_rl(character: Character, reference: Reference, tmp_path: Path):
    tr = PPOTrainer(PPOConfig(gym=GymConfig(characters=16, threads=1, compile=False)), character, reference,
                    tmp_path, progress=lambda m: None)
    try:
        alg, cfg = tr.alg, tr.cfg
        assert (alg.gamma, alg.lam, alg.num_mini_batches, alg.schedule) == (0.99, 0.95, 8192 // 512, "fixed")
        assert alg.storage.num_transitions_per_env == 8192 // 16
        assert [g["lr"] for g in alg.optimizer.param_groups] == [1e-4, 1e-3]
        linear = [m for m in alg.actor.mlp if isinstance(m, torch.nn.Linear)]
        assert [m.out_features for m in linear] == [256, 256, 3 * character.num_joints]
        assert isinstance(alg.actor.mlp[1], torch.nn.ELU)
        # The action noise is fixed at 0.2 and is not trained.
        std = alg.actor.distribution.std_param
        assert torch.allclose(std, torch.full_like(std, 0.2)) and not std.requires_grad
        assert all(p is not std for g in alg.optimizer.param_groups for p in g["params"])
        # The first policy is close to plain PD.
        with torch.no_grad():
            assert float(alg.actor(tr.env.get_observations()).abs().max()) < 0.1
        assert cfg.steps_per_update * cfg.gym.characters == 8192
    finally:
        tr.gym.close()


def test_the_checkpoint_policy_is_the_actors_mean(character: Character, reference: Reference, tmp_path: Path):
    tr = PPOTrainer(tiny_config(), character, reference, tmp_path, progress=lambda m: None)
    try:
        actor = tr.alg.get_policy()
        with torch.no_grad():
            for p in actor.mlp.parameters():
                p.add_(0.05 * torch.randn_like(p))
        policy = copy_actor_into(build_policy(tr.cfg, character, fit_stats(reference, character).state), actor)
        shard = tr.gym.shards[0]
        kin_next = shard.kinematic(1).kin
        with torch.no_grad():
            mean = actor(tr.env.get_observations()).reshape(8, -1, 3)
            expected = mask_hinges(mean, character.hinge_axes[1:], character.hinge_mask)
            assert torch.allclose(policy(shard.sim, kin_next), expected, atol=1e-6)
    finally:
        tr.gym.close()


def test_a_short_run_writes_a_run_folder_and_fits_the_value(character: Character, reference: Reference,
                                                           tmp_path: Path):
    messages: list[str] = []
    result = PPOTrainer(tiny_config(), character, reference, tmp_path, progress=messages.append).run(iterations=8)
    assert result["iterations"] == 8 and result["samples"] == 8 * 128
    assert any(m.startswith("reward weights from the zero policy") for m in messages)
    raw = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert is_ppo(raw) and from_dict(raw) == tiny_config()
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert {"seconds", "normalized_episode_length", "ppo/value", "ppo/surrogate", "ppo/reward"} <= set(rows[0])
    # The critic learns the returns: its loss falls from the first updates.
    assert rows[-1]["ppo/value"] < 0.5 * rows[0]["ppo/value"]
    state = checkpoint.load(tmp_path / checkpoint.CHECKPOINT)
    assert state["algorithm"] == "ppo" and state["iteration"] == 8
    assert set(state["reward_weights"]) == {"lpos", "lvel", "lrot", "lang", "hei", "up"}


@pytest.mark.parametrize("setting", ["rough", "drift_on_flat"])
def test_where_episodes_end_on_drift_the_actor_sees_the_drift(character: Character, reference: Reference,
                                                              tmp_path: Path, setting: str):
    """On rough ground, and on flat ground with gym.drift_on_flat, the gym ends episodes on the roots' drift
    (§4.2): the actor sees it (and the heights above the ground) as SuperTrack's policy does, and the policy
    of its checkpoint loads into the Policy that eval builds."""
    cfg = tiny_config()
    if setting == "rough":
        cfg.gym.terrain.kind = "rough"
    else:
        cfg.gym.drift_on_flat = True
    tr = PPOTrainer(cfg, character, reference, tmp_path, progress=lambda m: None)
    try:
        width = 2 * (16 * character.num_bodies + 3) + DRIFT_FEATURES
        obs = tr.env.get_observations()["policy"]
        assert obs.shape == (8, width) and tr.alg.actor.mlp[0].in_features == width
        shard = tr.gym.shards[0]
        drift = root_drift(shard.sim, shard.kin_next)
        assert torch.allclose(obs[:, -DRIFT_FEATURES:], drift) and drift.abs().max() > 0  # K_next is a frame on
        tr.run(iterations=1)
    finally:
        tr.gym.close()
    st = checkpoint.load(tmp_path / checkpoint.CHECKPOINT)
    build_policy(cfg, character, fit_stats(reference, character).state).load_state_dict(st["policy"])


def test_resume_continues_without_recalibrating(character: Character, reference: Reference, tmp_path: Path):
    PPOTrainer(tiny_config(), character, reference, tmp_path, progress=lambda m: None).run(iterations=2)
    before = checkpoint.load(tmp_path / checkpoint.CHECKPOINT)
    messages: list[str] = []
    tr = PPOTrainer(tiny_config(), character, reference, tmp_path, resume=True, progress=messages.append)
    assert tr.iteration == 2 and tr.env.weights == before["reward_weights"]
    result = tr.run(iterations=1)
    assert result["iterations"] == 3 and result["samples"] == 3 * 128
    assert not any(m.startswith("reward weights") for m in messages)


def test_resume_without_a_checkpoint_is_an_error(character: Character, reference: Reference, tmp_path: Path):
    with pytest.raises(SupertrackError, match="no checkpoint"):
        PPOTrainer(tiny_config(), character, reference, tmp_path, resume=True)


def test_an_update_that_does_not_divide_is_refused(character: Character, reference: Reference, tmp_path: Path):
    cfg = tiny_config()
    cfg.samples_per_update = 100
    with pytest.raises(SupertrackError, match="multiple of gym.characters"):
        PPOTrainer(cfg, character, reference, tmp_path)


def test_config_round_trips():
    cfg = PPOConfig()
    assert from_dict(to_dict(cfg)) == cfg and is_ppo(to_dict(cfg))
    assert (cfg.policy.lr, cfg.critic.lr, cfg.policy.noise, cfg.batch) == (1e-4, 1e-3, 0.2, 512)
    assert (cfg.policy.net.layers, cfg.policy.net.units, cfg.critic.net.layers) == (2, 256, 2)


def test_kept_storage_minibatches_hold_the_kept_transitions_only():
    """With some transitions of a [T=4, N=3] rollout dropped, every epoch's minibatches together hold each kept
    transition once and no dropped one, their advantages normalised over the kept alone; with all kept it is
    rsl_rl's storage."""
    T, N = 4, 3
    obs = TensorDict({"policy": torch.zeros(N, 1)}, batch_size=[N])
    st = KeptStorage("rl", N, T, obs, [2], "cpu")
    st.observations["policy"][:] = torch.arange(T * N, dtype=torch.float32).reshape(T, N, 1)  # each its index
    st.returns[:] = torch.arange(T * N, dtype=torch.float32).reshape(T, N, 1) ** 2
    st.values[:] = 1.0
    st.distribution_params = (torch.zeros(T, N, 2), torch.ones(T, N, 2))
    st.kept[:] = torch.tensor([[1, 0, 1]] * 2 + [[0, 1, 1]] * 2, dtype=torch.bool)  # episodes change at t = 2
    kept_ids = sorted(int(i) for i in st.kept.flatten().nonzero())
    batches = list(st.mini_batch_generator(num_mini_batches=2, num_epochs=2))
    assert len(batches) == 4
    for epoch in (batches[:2], batches[2:]):
        ids = sorted(int(i) for b in epoch for i in b.observations["policy"].flatten())
        assert ids == kept_ids
        adv = torch.cat([b.advantages for b in epoch])
        raw = torch.cat([b.returns - b.values for b in epoch])
        assert torch.allclose(adv, (raw - raw.mean()) / (raw.std() + 1e-8))
    st.kept[:] = True
    assert len([int(i) for b in list(st.mini_batch_generator(2, 1)) for i in b.observations["policy"].flatten()]) \
        == T * N


def test_keep_fraction_drops_whole_episodes(character: Character, reference: Reference, tmp_path: Path):
    """keep_fraction 0.5: the rollout is twice as long (16 -> 32 steps), each character's flag changes only where
    an episode ended, about half the episodes are kept, and the share reaches metrics.jsonl."""
    cfg = tiny_config()
    cfg.keep_fraction = 0.5
    tr = PPOTrainer(cfg, character, reference, tmp_path, progress=lambda m: None)
    assert (cfg.steps_per_update, cfg.rollout_steps, tr.alg.storage.num_transitions_per_env) == (16, 32, 32)
    result = tr.run(iterations=3)
    assert result["samples"] == 3 * 8 * 32
    st = tr.alg.storage
    kept, dones = st.kept, st.dones.view(st.num_transitions_per_env, -1).bool()
    changed = kept[1:] != kept[:-1]
    assert not (changed & ~dones[:-1]).any(), "a flag changed inside an episode"
    share = tr._draw_kept(20000).float().mean()
    assert abs(float(share) - 0.5) < 0.02
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert 0.0 <= rows[-1]["ppo/kept_share"] <= 1.0
    cfg.keep_fraction = 0.0
    with pytest.raises(SupertrackError, match=r"keep_fraction \(0.0\) must be in \(0, 1\]"):
        PPOTrainer(cfg, character, reference, tmp_path / "bad")


def test_snapshots_keep_the_policy_without_the_optimiser(character: Character, reference: Reference,
                                                        tmp_path: Path):
    """snapshot_every_s: the run keeps snapshots/<minutes>min.pt with the deterministic policy (what eval
    loads), not rsl_rl's optimiser state."""
    cfg = tiny_config()
    cfg.snapshot_every_s = 1e-3  # every iteration
    tr = PPOTrainer(cfg, character, reference, tmp_path, progress=lambda m: None)
    tr.run(iterations=6)
    snaps = sorted((tmp_path / "snapshots").glob("*.pt"))
    assert snaps, "no snapshot written"
    st = checkpoint.load(snaps[-1])
    assert {"policy", "iteration", "samples", "minutes", "algorithm"} <= set(st) and "rsl_rl" not in st
    build_policy(cfg, character, fit_stats(reference, character).state).load_state_dict(st["policy"])
