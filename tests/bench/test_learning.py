"""The learning benchmark's orchestration with stand-in processes: seeds one after the other, every snapshot
evaluated, thresholds and medians/worsts, resumption, the plot."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import TINY_TRAIN

from supertrack.baseline import config as ppo_config
from supertrack.bench import compare as cmp
from supertrack.bench import learning as bl
from supertrack.errors import SupertrackError
from supertrack.learn import config


class FakeProcess:
    """``train`` (and ``baseline ppo``, alike) writes a checkpoint (iteration 42), snapshots at 1, 2, 3 minutes
    (iterations 10, 20, 30) and a best.pt of 1.5 minutes (iteration 15); ``eval`` prints
    figures that grow with the snapshot's minutes, faster for higher seeds (seed s: episode length =
    minutes x (s + 1) / 4, capped at 1)."""

    def __init__(self, cmd: list[str], calls: list[list[str]]):
        calls.append(cmd)
        self.args = cmd
        self.returncode = 0
        args = cmd[3:]
        ppo = args[:2] == ["baseline", "ppo"]
        if args[0] == "train" or ppo:
            out = Path(args[args.index("--out") + 1])
            minutes = float(args[args.index("--minutes") + 1])
            (out / "snapshots").mkdir(parents=True, exist_ok=True)
            before = 0.0
            if "--resume" in args:
                before = float(torch.load(out / "checkpoint.pt")["seconds"]) / 60
            else:  # the config.yaml that train writes
                sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
                data, seed = args[args.index("--data") + 1], int(args[args.index("--seed") + 1])
                cfg = ppo_config.fresh(data, seed) if ppo else config.fresh(args[args.index("--preset") + 1], data,
                                                                            seed)
                config.save_yaml(config.apply_overrides(cfg, sets), out / "config.yaml")
            for m in (1.0, 2.0, 3.0):
                if before < m < before + minutes:
                    torch.save({"minutes": m + 0.01, "iteration": int(10 * m)}, out / "snapshots" / f"{m:06.2f}min.pt")
            torch.save({"seconds": 60.0 * (before + minutes) + 0.5, "iteration": 42}, out / "checkpoint.pt")
            torch.save({"minutes": 1.5, "normalized_episode_length": 0.4, "iteration": 15}, out / "best.pt")
            self.stdout = iter(["training...\n", json.dumps({"iterations": 42}) + "\n"])
        elif args[0] == "bench":  # bench world-model RUN
            self.stdout = iter([json.dumps({"benchmark": "world_model", "pos_err_m_8": 0.01, "pos_err_m_32": 0.05,
                                            "const_vel_pos_err_m_8": 0.02, "ratio_8": 0.5}) + "\n"])
        else:
            run = Path(args[1])
            name = args[args.index("--checkpoint") + 1] if "--checkpoint" in args else str(run / "checkpoint.pt")
            path = Path(name) if Path(name).exists() else run / "snapshots" / name
            st = torch.load(path)
            minutes = st.get("minutes", st.get("seconds", 0) / 60)
            seed = int(run.name.removeprefix("seed"))
            nel = min(1.0, minutes * (seed + 1) / 4) / (2 if "--raw-policy" in args else 1)
            survival = {"10s": nel, "60s": nel / 2}
            if float(args[args.index("--max-seconds") + 1]) < 60:
                del survival["60s"]
            self.stdout = iter([json.dumps({"normalized_episode_length": nel, "survival": survival,
                                            "pos_err_l_m": 0.1 / (1 + minutes), "rot_err_rad": 0.2}) + "\n"])

    def wait(self) -> int:
        return self.returncode


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    seen: list[list[str]] = []
    monkeypatch.setattr(bl, "_start", lambda cmd: FakeProcess(cmd, seen))
    monkeypatch.setattr(cmp, "_start", lambda cmd: FakeProcess(cmd, seen))
    return seen


def test_seeds_train_in_turn_and_every_snapshot_is_evaluated(calls: list[list[str]], tmp_path: Path):
    result = bl.bench_learning("deepmimic:walk", 4, 2, tmp_path, sets=["policy.lr=1e-4"], snapshot_minutes=1,
                               episodes=8, max_seconds=30, progress=lambda m: None)
    verbs = [c[3] for c in calls]
    assert verbs == ["train"] + ["eval"] * 5 + ["train"] + ["eval"] * 5
    assert calls[5][calls[5].index("--checkpoint") + 1] == str(tmp_path / "seed0" / "best.pt")
    train = calls[0]
    assert train[train.index("--seed") + 1] == "0" and calls[6][calls[6].index("--seed") + 1] == "1"
    assert "snapshot_every_s=60.0" in train and "policy.lr=1e-4" in train
    assert all(c[c.index("--episodes") + 1] == "8" and c[c.index("--max-seconds") + 1] == "30"
               for c in calls if c[3] == "eval")
    s0, s1 = result["per_seed"]["seed0"], result["per_seed"]["seed1"]
    assert [p["minutes"] for p in s0["curve"]] == [1.01, 2.01, 3.01, 4.01]
    assert [p["iteration"] for p in s0["curve"]] == [10, 20, 30, 42]  # each snapshot's own, the last checkpoint's
    # seed0: 0.2525, 0.5025, 0.7525, 1.0 -> first >= 0.5 at 2.01, >= 0.95 at 4.01; seed1 twice as fast.
    assert s0["minutes_to_0.5"] == 2.01 and s0["minutes_to_0.95"] == 4.01
    assert s0["best"] == {"minutes": 1.5, "iteration": 15, "normalized_episode_length": 0.375, "survival_10s": 0.375,
                          "survival_60s": None, "pos_err_l_m": pytest.approx(0.04), "rot_err_rad": 0.2,
                          "training_curve": 0.4}
    assert s1["minutes_to_0.5"] == 1.01 and s1["minutes_to_0.95"] == 2.01
    assert result["minutes_to_0.5_worst"] == 2.01 and result["minutes_to_0.5_median"] == pytest.approx(1.51)
    first = result["summary"][0]
    assert first["minutes"] == 1 and first["seeds"] == 2
    assert first["normalized_episode_length_worst"] == pytest.approx(0.2525)
    assert first["normalized_episode_length_median"] == pytest.approx((0.2525 + 0.505) / 2)
    assert first["pos_err_l_m_worst"] == pytest.approx(0.1 / 2.01)  # errors: the worst is the largest
    assert s0["final"]["normalized_episode_length"] == 1.0 and s0["iterations"] == 42
    assert Path(result["learning_png"]).stat().st_size > 0
    assert json.loads((tmp_path / "learning.json").read_text())["seeds"] == 2
    assert result["cpu"] and result["threads"] >= 1


def test_finished_seeds_and_evaluations_are_not_run_again(calls: list[list[str]], tmp_path: Path):
    bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, snapshot_minutes=1, progress=lambda m: None)
    calls.clear()
    messages: list[str] = []
    again = bl.bench_learning("deepmimic:walk", 2, 2, tmp_path, snapshot_minutes=1, progress=messages.append)
    assert [c[3] for c in calls] == ["train", "eval", "eval", "eval"]  # only seed1: a snapshot, the last, best.pt
    assert any("already trained" in m for m in messages)
    assert set(again["per_seed"]) == {"seed0", "seed1"}


def test_the_trained_weights_are_evaluated_beside_the_average_on_the_same_runs(calls: list[list[str]],
                                                                                tmp_path: Path):
    """raw_policy on a benchmark already run: nothing trains again, every snapshot, the last checkpoint and best.pt
    are evaluated with `eval --raw-policy` into evals_raw/ and learning_raw.json; the average's evaluations and
    learning.json stay as they were."""
    sets = ["policy.ema=0.995"]
    avg = bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, sets=sets, snapshot_minutes=1, progress=lambda m: None)
    before = (tmp_path / "learning.json").read_text()
    calls.clear()
    raw = bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, sets=sets, snapshot_minutes=1, raw_policy=True,
                            progress=lambda m: None)
    assert [c[3] for c in calls] == ["eval"] * 3 and all("--raw-policy" in c for c in calls)
    seed0 = tmp_path / "seed0"
    names = {d: sorted(p.name for p in (seed0 / d).iterdir()) for d in ("evals", "evals_raw")}
    assert names["evals_raw"] == names["evals"] and len(names["evals"]) == 3
    for a, r in zip(avg["per_seed"]["seed0"]["curve"], raw["per_seed"]["seed0"]["curve"], strict=True):
        assert r["normalized_episode_length"] == pytest.approx(a["normalized_episode_length"] / 2)
    assert (tmp_path / "learning.json").read_text() == before
    saved = json.loads((tmp_path / "learning_raw.json").read_text())
    assert saved["eval"]["raw_policy"] is True and Path(saved["learning_png"]).name == "learning_raw.png"
    calls.clear()
    bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, sets=sets, snapshot_minutes=1, raw_policy=True,
                      progress=lambda m: None)
    assert calls == []  # both sets of evaluations are kept


def test_a_shorter_training_is_continued_up_to_the_budget(calls: list[list[str]], tmp_path: Path):
    """A seed trained for 2 of 4 minutes (an earlier, shorter benchmark) is resumed for the other 2: its
    snapshots are kept, its last checkpoint is kept as the snapshot of its minutes (none was taken there),
    the evaluations of its last checkpoint and best.pt are made again, those of its snapshots are not."""
    bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, snapshot_minutes=1, progress=lambda m: None)
    run = tmp_path / "seed0"
    assert sorted(p.name for p in (run / "evals").iterdir()) == ["001.00min.json", "best.json", "checkpoint.json"]
    calls.clear()
    messages: list[str] = []
    result = bl.bench_learning("deepmimic:walk", 4, 1, tmp_path, snapshot_minutes=1, progress=messages.append)
    train = calls[0]
    assert train[3:] == ["train", "--out", str(run), "--resume", "--minutes", "1.9917", "--json"]
    evaluated = [c[c.index("--checkpoint") + 1] for c in calls[1:]]
    assert evaluated == ["002.01min.pt", "003.00min.pt", str(run / "checkpoint.pt"), str(run / "best.pt")]
    assert [p["minutes"] for p in result["per_seed"]["seed0"]["curve"]] == [1.01, 2.01, 3.01, 4.01]
    assert any("holds 2.01 of the 4 min: continuing it (--resume)" in m for m in messages)


def test_a_folder_without_a_checkpoint_is_started_again(calls: list[list[str]], tmp_path: Path):
    run = tmp_path / "seed0"
    run.mkdir()
    (run / "stale.txt").write_text("x")
    messages: list[str] = []
    bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, snapshot_minutes=1, progress=messages.append)
    assert [c[3] for c in calls][0] == "train" and "--resume" not in calls[0]
    assert not (run / "stale.txt").exists()
    assert any("holds no checkpoint: starting it again" in m for m in messages)


def test_a_run_of_other_settings_is_an_error_not_reused(calls: list[list[str]], tmp_path: Path):
    """A folder trained with another --set (or under a preset that has changed since) is refused, naming the
    setting, whether it is finished or not; nothing is trained or evaluated."""
    bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, snapshot_minutes=1, progress=lambda m: None)
    calls.clear()
    for minutes in (2, 4):
        with pytest.raises(SupertrackError, match=r"policy\.lr: 0\.0003 -> 0\.0001.*pass another --out"):
            bl.bench_learning("deepmimic:walk", minutes, 1, tmp_path, sets=["policy.lr=1e-4"], snapshot_minutes=1,
                              progress=lambda m: None)
    with pytest.raises(SupertrackError, match=r"snapshot_every_s: 60\.0 -> 30\.0"):
        bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, snapshot_minutes=0.5, progress=lambda m: None)
    assert calls == []
    with pytest.raises(SupertrackError, match="unknown setting 'policy.nope'"):
        bl.bench_learning("deepmimic:walk", 2, 1, tmp_path / "other", sets=["policy.nope=1"], progress=lambda m: None)


def test_ppo_seeds_train_with_baseline_ppo(calls: list[list[str]], tmp_path: Path):
    """method="ppo": each seed is `baseline ppo` (no --preset) with the snapshot cadence and the settings, its
    snapshots are evaluated alike, and a resume continues it with `baseline ppo --resume`; a folder of PPO
    settings is checked against the PPO configuration."""
    result = bl.bench_learning("deepmimic:walk", 2, 1, tmp_path, sets=["keep_fraction=0.3"], snapshot_minutes=1,
                               method="ppo", progress=lambda m: None)
    train = calls[0]
    assert train[3:5] == ["baseline", "ppo"] and "--preset" not in train
    assert "snapshot_every_s=60.0" in train and "keep_fraction=0.3" in train
    assert [c[3] for c in calls[1:]] == ["eval"] * 3
    assert result["method"] == "ppo" and result["preset"] is None
    calls.clear()
    bl.bench_learning("deepmimic:walk", 4, 1, tmp_path, sets=["keep_fraction=0.3"], snapshot_minutes=1,
                      method="ppo", progress=lambda m: None)
    assert calls[0][3:] == ["baseline", "ppo", "--out", str(tmp_path / "seed0"), "--resume", "--minutes", "1.9917",
                            "--json"]
    with pytest.raises(SupertrackError, match=r"keep_fraction: 0\.3 -> 1\.0"):
        bl.bench_learning("deepmimic:walk", 4, 1, tmp_path, snapshot_minutes=1, method="ppo", progress=lambda m: None)
    with pytest.raises(SupertrackError, match="one configuration"):
        bl.bench_learning("deepmimic:walk", 4, 1, tmp_path / "x", preset="paper", method="ppo")
    with pytest.raises(SupertrackError, match="unknown method 'sac'"):
        bl.bench_learning("deepmimic:walk", 4, 1, tmp_path / "x", method="sac")


def test_a_seed_that_never_gets_there_has_no_minutes():
    curve = [{"minutes": 1.0, "normalized_episode_length": 0.2}, {"minutes": 2.0, "normalized_episode_length": 0.4}]
    assert bl.first_minutes(curve, 0.5) is None
    assert bl._median_or_none([1.0, None, None]) is None and bl._median_or_none([1.0, 2.0, None]) == 2.0


def test_bad_arguments_are_an_error(tmp_path: Path):
    with pytest.raises(SupertrackError, match="--seeds"):
        bl.bench_learning("deepmimic:walk", 1, 0, tmp_path)


SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.mark.skipif(not SHARED_DATA.exists(), reason="needs the shared motion data")
def test_train_keeps_snapshots_that_eval_takes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]):
    """The real commands: `train --set snapshot_every_s=...` keeps snapshots, `eval --checkpoint NAME` evaluates
    one of them, and a name that is not there is one clear error listing those that are."""
    from supertrack.cli import main

    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(SHARED_DATA / "deepmimic"))
    run = tmp_path / "run"
    small = [*TINY_TRAIN, "snapshot_every_s=0.01"]
    assert main(["train", "--data", "deepmimic:walk", "--iterations", "3", "--out", str(run),
                 *[a for s in small for a in ("--set", s)]]) == 0
    snaps = sorted(p.name for p in (run / "snapshots").glob("*.pt"))
    assert snaps
    # The config that train writes is the one bench learning expects of a seed it would train this way.
    wanted = config.apply_overrides(config.fresh("cpu", "deepmimic:walk", 0), small)
    assert config.differences(config.load_yaml(run / "config.yaml"), wanted) == []
    capsys.readouterr()
    assert main(["eval", str(run), "--checkpoint", snaps[0], "--episodes", "2", "--max-seconds", "1", "--no-plots",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert 0 < res["normalized_episode_length"] <= 1
    assert main(["eval", str(run), "--checkpoint", "nope.pt"]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and snaps[0] in err


def test_the_command_prints_each_seed_and_the_json(calls: list[list[str]], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]):
    """`supertrack bench learning` prints one line a seed, the medians, and the JSON object last; a horizon under
    60 s (no survival at 60 s) still prints."""
    from supertrack.cli import main

    assert main(["bench", "learning", "--minutes", "2", "--seeds", "2", "--snapshot-minutes", "1", "--max-seconds",
                 "30", "--out", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("seed1: 1.0 min (it. 10) 0.505, ") for line in out)
    assert any(line.startswith("final, median over 2 seeds") and "at 60 s n/a" in line for line in out)
    assert json.loads(out[-1])["benchmark"] == "learning"
