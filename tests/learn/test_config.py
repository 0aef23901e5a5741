"""Tests of the training configuration: presets, the config.yaml round trip, and --set overrides."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

from supertrack.learn.config import TrainConfig, apply_overrides, from_dict, load_yaml, preset, save_yaml, to_dict
from supertrack.learn.networks import NetConfig


def test_presets_carry_their_names_and_sizes():
    """'cpu' and 'paper' are the known presets; 'paper' has Table 1's sizes (and no average of the weights)."""
    cpu, paper = preset("cpu"), preset("paper")
    assert cpu.preset == "cpu" and paper.preset == "paper"
    assert paper.world_model.net == NetConfig(5, 1024) and paper.policy.net == NetConfig(5, 1024)
    assert (paper.world_model.batch, paper.policy.batch) == (2048, 1024)
    assert (paper.world_model.window, paper.policy.window) == (8, 32)
    assert (paper.world_model.lr, paper.policy.lr) == (1e-3, 1e-4)
    assert paper.gym.characters == 256 and paper.policy.sigma == 0.1
    assert paper.gym.threads == min(os.cpu_count() or 1, 256) and not paper.gym_inline  # a shard a core
    assert cpu.gym.threads == 1 and cpu.gym_inline  # the 2-core layout the cpu preset was measured with
    assert cpu.world_model.window == 8 and cpu.policy.window == 32
    assert (cpu.world_model.lr, cpu.policy.lr) == (3e-3, 3e-4)  # README "Presets": 3x the paper's each
    assert (cpu.world_model.batch, cpu.policy.batch) == (256, 64)  # README "Presets": small batches, more iterations
    assert (cpu.policy.ema, paper.policy.ema) == (0.995, 0.0)  # the weight average: the cpu preset's, not Table 1's
    assert cpu.policy.ema_warmup and not paper.policy.ema_warmup  # its decay warmed up (README "Presets")


def test_unknown_preset_is_a_value_error():
    """An unknown preset name raises ValueError naming the known ones."""
    with pytest.raises(ValueError, match="cpu"):
        preset("gpu")


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_yaml_round_trip(tmp_path: Path, name: str):
    """A config saved to config.yaml and loaded back equals the original, field for field."""
    cfg = preset(name)
    cfg.data = ["a.bvh", "deepmimic:walk,run"]
    cfg.gym.characters, cfg.policy.net, cfg.seed, cfg.keep_fraction = 7, NetConfig(2, 64), 5, 0.5
    save_yaml(cfg, tmp_path / "config.yaml")
    back = load_yaml(tmp_path / "config.yaml")
    assert isinstance(back, TrainConfig) and back == cfg
    assert to_dict(back) == to_dict(cfg)


def test_unknown_config_key_is_an_error():
    """from_dict refuses keys it does not know."""
    d = to_dict(preset("cpu"))
    d["no_such_setting"] = 1
    with pytest.raises(TypeError):
        from_dict(d)


def test_overrides_take_the_settings_types():
    """--set values: booleans are true/false words, numbers must parse, a list setting gets the one item given."""
    cfg = apply_overrides(preset("cpu"), ["bf16=TRUE", "compile=off", "gym.characters=32", "policy.lr=3e-4",
                                          "data=deepmimic:walk,run"])
    assert cfg.bf16 is True and cfg.compile is False and cfg.gym.characters == 32 and cfg.policy.lr == 3e-4
    assert cfg.data == ["deepmimic:walk,run"]


@pytest.mark.parametrize(("item", "message"), [
    ("bf16=ture", "setting 'bf16' takes true or false, not 'ture'"),
    ("gym.characters=many", "setting 'gym.characters' takes an integer, not 'many'"),
    ("gym.characters=1.5", "setting 'gym.characters' takes an integer, not '1.5'"),
    ("policy.lr=fast", "setting 'policy.lr' takes a number, not 'fast'"),
    ("data=", "setting 'data' takes a value"),
    ("policy.nope=1", "unknown setting 'policy.nope'"),
    ("bf16", "is not KEY=VALUE"),
])
def test_bad_overrides_name_the_key_and_what_it_takes(item: str, message: str):
    with pytest.raises(ValueError, match=re.escape(message)):
        apply_overrides(preset("cpu"), [item])
