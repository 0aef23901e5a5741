"""`supertrack experiment NAME`'s orchestration with stand-in processes: each variant one bench learning with its
settings, the JSON and the plot, resumption, bad names."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_learning import FakeProcess

from supertrack.baseline import config as ppo_config
from supertrack.bench import experiment as xp
from supertrack.bench import learning as bl
from supertrack.errors import SupertrackError
from supertrack.learn.config import apply_overrides, preset


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    seen: list[list[str]] = []
    monkeypatch.setattr(bl, "_start", lambda cmd: FakeProcess(cmd, seen))
    return seen


def test_each_variant_trains_with_its_settings(calls: list[list[str]], tmp_path: Path):
    """policy-lag: three variants, each its own folder and `train --set policy_lag=N`, one seed of the minutes
    asked; the JSON holds every variant's summary and the paper's claim, and the plot is written."""
    result = xp.run_experiment("policy-lag", tmp_path, minutes=2, progress=lambda m: None)
    trains = [c for c in calls if c[3] == "train"]
    assert len(trains) == 3
    for c, lag in zip(trains, (1, 15, 100), strict=True):
        assert f"policy_lag={lag}" in c and c[c.index("--minutes") + 1] == "2" and c[c.index("--seed") + 1] == "0"
        assert c[c.index("--out") + 1] == str(tmp_path / f"lag_{lag}" / "seed0")
    assert list(result["variants"]) == ["lag 1", "lag 15", "lag 100"]
    v = result["variants"]["lag 15"]
    assert v["sets"] == ["policy_lag=15"]
    assert v["final"]["normalized_episode_length_median"] == pytest.approx(120.5 / 60 / 4)
    assert "Fig. 11" in result["claim"] and result["seeds"] == 1 and result["minutes"] == 2
    assert json.loads((tmp_path / "policy-lag.json").read_text())["experiment"] == "policy-lag"
    assert (tmp_path / "policy-lag.png").stat().st_size > 0
    calls.clear()
    xp.run_experiment("policy-lag", tmp_path, minutes=2, progress=lambda m: None)
    assert calls == []  # every variant already there: nothing trained or evaluated again
    # Settings for every training go before each variant's own.
    xp.run_experiment("policy-lag", tmp_path / "small", minutes=2, sets=["policy.net.units=64"],
                      progress=lambda m: None)
    train = next(c for c in calls if c[3] == "train")
    assert train.index("policy.net.units=64") < train.index("policy_lag=1")


def test_every_experiments_settings_are_real_settings():
    """Each variant's --set items apply to the cpu preset, or a PPO arm's to the PPO configuration (a typo
    would only fail an hour into a run)."""
    for exp in xp.EXPERIMENTS.values():
        assert (exp.variants or exp.kind == "compare") and exp.claim
        for v in exp.variants:
            assert v.method in ("supertrack", "ppo")
            apply_overrides(ppo_config.fresh(exp.data, 0) if v.method == "ppo" else preset("cpu"), list(v.sets))


def test_episode_drop_runs_ppo_arms_with_baseline_ppo(calls: list[list[str]], tmp_path: Path):
    """episode-drop: SuperTrack and PPO, each keeping 100% and 30% of the episodes; the experiment's --set goes to
    the SuperTrack arms only (PPO's configuration has other keys)."""
    result = xp.run_experiment("episode-drop", tmp_path, minutes=2, sets=["policy.net.units=64"],
                               progress=lambda m: None)
    trains = [c for c in calls if c[3] in ("train", "baseline")]
    assert [c[3] for c in trains] == ["train", "train", "baseline", "baseline"]
    assert ["keep_fraction=0.3" in c for c in trains] == [False, True, False, True]
    assert ["policy.net.units=64" in c for c in trains] == [True, True, False, False]
    assert [v["method"] for v in result["variants"].values()] == ["supertrack", "supertrack", "ppo", "ppo"]
    assert trains[3][trains[3].index("--out") + 1] == str(tmp_path / "PPO_keep_30" / "seed0")


def test_an_unknown_experiment_lists_the_known(tmp_path: Path):
    with pytest.raises(SupertrackError, match=r"unknown experiment 'lag'; known: \['policy-lag'"):
        xp.run_experiment("lag", tmp_path)


def test_the_help_lists_each_experiments_arms_and_defaults():
    """`experiment --help` names each experiment's arms, seeds, minutes and data (not a count of variants:
    imbalance has none, it compares two methods)."""
    assert xp.EXPERIMENTS["policy-lag"].describe() == (
        "policy-lag (lag 1 / lag 15 / lag 100: 1 seed x 10 min on deepmimic:walk)")
    assert xp.EXPERIMENTS["seeds"].describe().endswith(": 3 seeds x 7.5 min on deepmimic:walk)")
    assert xp.EXPERIMENTS["imbalance"].describe().startswith("imbalance (SuperTrack against PPO: 1 seed x 15")
    assert xp.EXPERIMENTS["transfer"].describe().endswith(", after a 10-min run on deepmimic:walk,run)")


def test_the_command_prints_each_variant_and_the_json(calls: list[list[str]], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]):
    from supertrack.cli import main

    assert main(["experiment", "targets", "--minutes", "2", "--out", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("  offsets: final episode length 0.502") and line.endswith("first >= 0.5 at 2.01 min")
               for line in out)
    assert any(line.startswith("  absolute: final episode length") for line in out)
    assert json.loads(out[-1])["variants"]["absolute"]["sets"] == ["gym.targets=absolute"]
    assert main(["experiment", "targets", "--minutes", "1", "--out", str(tmp_path / "short")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("  offsets: final episode length 0.25") and line.endswith("; never >= 0.5")
               for line in out)


def test_transfer_trains_a_base_then_starts_variants_from_it(calls: list[list[str]], tmp_path: Path):
    """transfer: a base run on walk and run, its zero-shot evaluation on the stylised walks, then from-scratch,
    fine-tuned (init_from the base, body frozen) and world-model-only variants on them."""
    result = xp.run_experiment("transfer", tmp_path, minutes=2, progress=lambda m: None)
    trains = [c for c in calls if c[3] == "train"]
    base = tmp_path / "base" / "seed0"
    assert trains[0][trains[0].index("--data") + 1] == "deepmimic:walk,run"
    assert trains[0][trains[0].index("--out") + 1] == str(base)
    zero = next(c for c in calls if c[3] == "eval" and "--data" in c)
    assert zero[4] == str(base) and zero[zero.index("--data") + 1] == "deepmimic:jog,zombie_walk,stealthy_walk"
    assert "init_from" not in " ".join(trains[1])
    assert f"init_from={base}" in trains[2] and "freeze=policy-body" in trains[2]
    assert f"init_from={base}" in trains[3] and "init_parts=world_model" in trains[3]
    assert result["base"]["zero_shot"]["normalized_episode_length"] == pytest.approx(1.0)  # the fake base: 10 min
    assert (tmp_path / "zero_shot.json").exists() and (tmp_path / "transfer.png").stat().st_size > 0


def test_the_world_model_experiment_measures_each_seeds_open_loop_error(calls: list[list[str]], tmp_path: Path):
    result = xp.run_experiment("world-model", tmp_path, minutes=2, progress=lambda m: None)
    benches = [c for c in calls if c[3] == "bench"]
    assert [c[4:6] for c in benches] == [["world-model", str(tmp_path / "accelerations" / "seed0")],
                                         ["world-model", str(tmp_path / "velocities" / "seed0")]]
    assert result["variants"]["velocities"]["open_loop"]["seed0"] == {"pos_err_m_8": 0.01, "pos_err_m_32": 0.05,
                                                                      "const_vel_pos_err_m_8": 0.02, "ratio_8": 0.5}
    calls.clear()
    xp.run_experiment("world-model", tmp_path, minutes=2, progress=lambda m: None)
    assert calls == []


def test_the_command_prints_open_loop_and_zero_shot_figures(calls: list[list[str]], tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]):
    from supertrack.cli import main

    assert main(["experiment", "world-model", "--minutes", "2", "--out", str(tmp_path / "wm")]) == 0
    assert "seed0 world model open loop: 0.0100 m after 8 frames" in capsys.readouterr().out
    assert main(["experiment", "transfer", "--minutes", "2", "--out", str(tmp_path / "tr")]) == 0
    assert "zero-shot (deepmimic:walk,run, 10 min): episode length 1.000" in capsys.readouterr().out


def test_imbalance_compares_supertrack_and_ppo_clip_by_clip(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]):
    """imbalance: bench compare on walk*10 with four rarer clips, then `eval --per-clip` of each method; the JSON
    holds both methods' per-clip figures and the plot is written; a second call runs nothing."""
    from test_compare import FakeProcess as CompareProcess

    from supertrack.bench import compare as cmp

    seen: list[list[str]] = []
    clips = ["walk", "run", "jump", "kick", "punch"]

    class PerClip:
        def __init__(self, cmd: list[str]):
            seen.append(cmd)
            self.args, self.returncode = cmd, 0
            ppo = "ppo" in cmd[4]
            rows = [{"clip": c, "normalized_episode_length": (1.0 if c == "walk" or not ppo else 0.2),
                     "survival": {"10s": 0.5}} for c in clips]
            self.stdout = iter([json.dumps({"overall": rows[0], "per_clip": rows}) + "\n"])

        def wait(self) -> int:
            return 0

    monkeypatch.setattr(cmp, "_start", lambda cmd: CompareProcess(cmd, seen, None))
    monkeypatch.setattr(bl, "_start", PerClip)
    result = xp.run_experiment("imbalance", tmp_path, minutes=2, progress=lambda m: None)
    assert [c[3] for c in seen] == ["train", "baseline", "eval", "eval", "eval", "eval"]
    assert seen[0][seen[0].index("--data") + 1] == "deepmimic:walk*10,run,jump,kick,punch"
    assert all("--per-clip" in c for c in seen[4:])
    ppo = {r["clip"]: r["normalized_episode_length"] for r in result["per_clip"]["ppo"]["per_clip"]}
    assert ppo["walk"] == 1.0 and ppo["punch"] == 0.2
    assert result["compare"]["supertrack"]["iterations"] == 7 and (tmp_path / "imbalance.png").stat().st_size > 0
    seen.clear()
    from supertrack.cli import main

    assert main(["experiment", "imbalance", "--minutes", "2", "--out", str(tmp_path)]) == 0
    assert [c[3] for c in seen] == ["eval", "eval"]  # the comparison's own evaluations; trainings and per clip kept
    out = capsys.readouterr().out
    assert "  punch: SuperTrack (cpu preset) 1.000, PPO (rsl_rl, Table 3) 0.200" in out
