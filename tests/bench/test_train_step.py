"""bench train-step on a tiny preset: it fills the buffer, times both networks' steps and the gym, and runs with
no motion data (the synthetic motion it writes itself)."""

from __future__ import annotations

import json

import pytest

from supertrack.bench.train_step import bench_train_step

TINY = ["compile=false", "gym.compile=false", "gym.characters=8", "world_model.net.units=32",
        "policy.net.units=32", "world_model.batch=16", "policy.batch=8", "policy.window=8", "min_buffer_frames=200"]


def test_it_times_both_steps_and_the_gym_without_data(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv("SUPERTRACK_DATA_DIR", raising=False)
    r = bench_train_step("cpu", None, steps=2, warmup=1, gym_seconds=0.5, threads=1, sets=TINY,
                         progress=lambda m: None)
    assert r["data"] == "synthetic DeepMimic motion" and r["device"] in ("cpu", "cuda")
    for part in ("world_model", "policy"):
        assert r[part]["steps_per_s"] > 0 and r[part]["first_step_s"] > 0 and r[part]["net"] == "3 x 32"
    assert r["iterations_per_s"] < min(r["world_model"]["steps_per_s"], r["policy"]["steps_per_s"])
    assert r["gym"]["samples_per_s"] > 0 and r["gym"]["characters"] == 8 and r["gym"]["threads"] == 1
    assert (r["compile"], r["compile_scope"], r["compile_mode"]) == (False, "frame", "default")
    assert r["cpu"] and json.dumps(r)


def test_the_command_prints_the_figures(capsys: pytest.CaptureFixture[str]):
    from supertrack.cli import main

    args = ["bench", "train-step", "--preset", "cpu", "--steps", "1", "--gym-seconds", "0.3", "--threads", "1",
            *[a for s in TINY for a in ("--set", s)], "--json"]
    assert main(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert "steps/s" in out[-2] and json.loads(out[-1])["benchmark"] == "train_step"
    assert main(["bench", "train-step", "--set", "policy.nope=1"]) == 2
