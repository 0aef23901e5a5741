"""bench gatherers: the steady rates of a run's log against a worked case, and a real two-run benchmark
(in-process, then 1 Ray gatherer) of tiny settings on the synthetic DeepMimic motion, through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from supertrack.bench.gatherers import steady_rates
from supertrack.cli import main
from supertrack.errors import SupertrackError
from supertrack.mocap.synthetic import write_synthetic_deepmimic


def test_steady_rates_leave_the_warm_up_out():
    rows = [{"seconds": 5.0, "iteration": 0, "samples": 1000},
            {"seconds": 20.0, "iteration": 10, "samples": 5000, "gym/policy_lag_it": 3.0},
            {"seconds": 30.0, "iteration": 40, "samples": 9000, "gym/policy_lag_it": 1.0},
            {"seconds": 40.0, "iteration": 70, "samples": 13000, "gym/policy_lag_it": 2.0, "gatherers/restarts": 1}]
    r = steady_rates(rows, warmup_s=20.0)  # rows 2-4: 60 iterations and 8,000 samples in 20 s
    assert r == {"iterations_per_s": 3.0, "samples_per_s": 400.0, "over_s": 20.0, "policy_lag_it": 2.0,
                 "gatherer_restarts": 1}
    assert steady_rates(rows[:1] + rows[1:2] + rows[2:3], 0.0)["policy_lag_it"] == 2.0
    with pytest.raises(SupertrackError, match="fewer than 2 log rows after 35 s"):
        steady_rates(rows, warmup_s=35.0)


TINY = ["compile=false", "gym.compile=false", "gym.characters=8", "world_model.net.units=32", "policy.net.units=32",
        "world_model.batch=16", "policy.batch=8", "policy.window=8", "min_buffer_frames=200", "log_every_s=1",
        "learner_threads=1"]


def test_bench_gatherers_in_process_then_one_gatherer(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    pytest.importorskip("ray")
    data = str(write_synthetic_deepmimic(tmp_path / "motion"))
    out = tmp_path / "bench"
    assert main(["bench", "gatherers", "--data", data, "--counts", "0,1", "--minutes", "0.5", "--warmup-s", "12",
                 "--out", str(out), "--json", *[a for s in TINY for a in ("--set", s)]]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    r = json.loads(lines[-1])
    assert r == json.loads((out / "gatherers.json").read_text())
    assert [run["gatherers"] for run in r["runs"]] == [0, 1] and r["baseline"] == "0 gatherers"
    for run in r["runs"]:
        assert run["iterations_per_s"] > 0 and run["samples_per_s"] > 0 and run["gatherer_restarts"] == 0
        assert run["policy_lag_it"] is not None and run["policy_lag_it"] >= 0
    assert r["runs"][0]["iterations_ratio"] == 1.0
    assert r["runs"][1]["samples_ratio"] == pytest.approx(r["runs"][1]["samples_per_s"] / r["runs"][0]["samples_per_s"],
                                                          abs=1e-3)
    assert r["threads"] == 1 and r["cpu"] and any(line.startswith("1 gatherers: ") for line in lines)
    assert "Ray gatherer" in "\n".join(lines)  # train said where its gym runs


def test_bench_gatherers_refuses_bad_counts(capsys: pytest.CaptureFixture[str]):
    assert main(["bench", "gatherers", "--counts", "0,x"]) == 2
    assert "--counts '0,x': numbers of gatherers" in capsys.readouterr().err
    assert main(["bench", "gatherers", "--minutes", "1", "--warmup-s", "60"]) == 2
    assert "leaves nothing after --warmup-s 60" in capsys.readouterr().err
