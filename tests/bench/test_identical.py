"""Tests of bench identical: checkpoints compared part by part, to the bit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from supertrack.bench.identical import compare_part, compare_runs
from supertrack.errors import SupertrackError
from supertrack.learn import checkpoint


def write_run(folder: Path, scale: float = 1.0, iteration: int = 10, extra: bool = False) -> Path:
    """A run folder whose checkpoint holds small networks and optimiser states (``scale`` x fixed values)."""
    folder.mkdir(parents=True)
    w = torch.arange(6.0).reshape(2, 3) * scale
    state = {"iteration": iteration, "samples": 100 * iteration,
             "world_model": {"net.0.weight": w, "net.0.bias": torch.ones(2)},
             "policy": {"net.0.weight": -w, **({"net.1.weight": torch.zeros(1)} if extra else {})},
             "wm_opt": {"state": {0: {"step": torch.tensor(float(iteration)), "exp_avg": w / 10}}, "param_groups": []},
             "pol_opt": {"state": {}, "param_groups": [{"lr": 1e-3}]}}
    checkpoint.save_atomic(state, folder / checkpoint.CHECKPOINT)
    return folder


def test_equal_runs_are_identical_and_a_changed_value_is_found(tmp_path: Path):
    a, b = write_run(tmp_path / "a"), write_run(tmp_path / "b")
    c = write_run(tmp_path / "c", scale=1.0 + 2**-20)  # one ulp-scale change of the weights
    r = compare_runs([a, b, c])
    assert r["identical"] is False and r["iteration"] == 10 and r["samples"] == 1000
    same, other = r["against"]
    assert same["identical"] and all(p["equal"] for p in same["parts"].values())
    assert list(same["parts"]) == ["world_model", "policy", "wm_opt", "pol_opt"]  # no policy_ema in these
    assert not other["identical"]
    assert not other["parts"]["world_model"]["equal"] and other["parts"]["pol_opt"]["equal"]
    assert other["parts"]["world_model"]["max_abs_diff"] == pytest.approx(5 * 2**-20)  # the largest weight is 5


def test_a_different_iteration_or_layout_is_not_identical(tmp_path: Path):
    a = write_run(tmp_path / "a")
    later = write_run(tmp_path / "later", iteration=11)
    r = compare_runs([a, later])
    assert not r["identical"]  # its optimiser step count differs, and its iteration
    assert compare_part({"x": torch.zeros(2)}, {"x": torch.zeros(3)}) == {
        "equal": False, "max_abs_diff": 0.0, "tensors": 0, "unlike": ["x"]}
    extra = write_run(tmp_path / "extra", extra=True)
    part = compare_runs([a, extra])["against"][0]["parts"]["policy"]
    assert not part["equal"] and part["unlike"] == ["net.1.weight"] and part["max_abs_diff"] == 0.0


def test_bad_input_is_a_clear_error(tmp_path: Path):
    a = write_run(tmp_path / "a")
    with pytest.raises(SupertrackError, match="two runs or more"):
        compare_runs([a])
    with pytest.raises(SupertrackError, match="no checkpoint in"):
        compare_runs([a, tmp_path / "nothing"])


def test_cli_prints_the_verdict_and_json(tmp_path: Path):
    a, b = write_run(tmp_path / "a"), write_run(tmp_path / "b", scale=2.0)
    cmd = [sys.executable, "-m", "supertrack.cli", "bench", "identical", str(a), str(a / "checkpoint.pt"), str(b)]
    out = subprocess.run([*cmd, "--json"], capture_output=True, text=True, check=True).stdout
    assert "IDENTICAL" in out and "DIFFERENT" in out and "world_model differs (largest difference 5)" in out
    assert json.loads(out.strip().splitlines()[-1])["identical"] is False
