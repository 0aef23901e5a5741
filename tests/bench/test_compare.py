"""The comparison's orchestration with stand-in processes: order, resumption, ratios, the plot."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from supertrack.baseline import config as ppo_config
from supertrack.bench import compare as cmp
from supertrack.errors import SupertrackError
from supertrack.learn import config as st_config

EVALS = {
    "supertrack": {"normalized_episode_length": 0.9, "normalized_episode_length_ci95": 0.05,
                   "survival": {"5s": 1.0, "10s": 0.8}, "pos_err_l_m": 0.03, "pos_err_w_m": 2.0,
                   "rot_err_rad": 0.1},
    "ppo": {"normalized_episode_length": 0.3, "normalized_episode_length_ci95": 0.05,
            "survival": {"5s": 0.2, "10s": 0.0}, "pos_err_l_m": 0.06, "pos_err_w_m": 1.0,
            "rot_err_rad": 0.4},
}


class FakeProcess:
    """Prints what the real command's last lines would be; training writes a metrics.jsonl."""

    def __init__(self, cmd: list[str], calls: list[list[str]], fail: str | None):
        calls.append(cmd)
        self.args = cmd
        args = cmd[3:]  # after python -m supertrack.cli
        name = "ppo" if args[0] == "baseline" or "ppo" in args[1] else "supertrack"
        self.returncode = 1 if fail == args[0] else 0
        if args[0] in ("train", "baseline"):
            out = Path(args[args.index("--out") + 1])
            out.mkdir(parents=True, exist_ok=True)
            rows = [{"seconds": 60.0 * i, "normalized_episode_length": 0.1 + 0.01 * i} for i in range(5)]
            (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
            data, seed = args[args.index("--data") + 1], int(args[args.index("--seed") + 1])
            cfg = ppo_config.fresh(data, seed) if name == "ppo" else st_config.fresh("cpu", data, seed)
            st_config.save_yaml(cfg, out / "config.yaml")
            torch.save({"seconds": 60.0 * float(args[args.index("--minutes") + 1]) + 0.5}, out / "checkpoint.pt")
            self.stdout = iter(["training...\n", json.dumps({"iterations": 7, "samples": 700}) + "\n"])
        else:
            self.stdout = iter(["evaluating...\n", json.dumps(EVALS[name]) + "\n"])

    def wait(self) -> int:
        return self.returncode


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[list[str]]:
    seen: list[list[str]] = []
    monkeypatch.setattr(cmp, "_start", lambda cmd: FakeProcess(cmd, seen, None))
    return seen


def test_compare_trains_both_then_evaluates_both(calls: list[list[str]], tmp_path: Path):
    result = cmp.compare("deepmimic:walk", 30, 3, tmp_path, episodes=16, max_seconds=20, progress=lambda m: None)
    verbs = [c[3] for c in calls]
    assert verbs == ["train", "baseline", "eval", "eval"]
    assert all(c[c.index("--seed") + 1] == "3" for c in calls)
    assert calls[0][calls[0].index("--preset") + 1] == "cpu" and calls[1][4] == "ppo"
    assert all(c[c.index("--minutes") + 1] == "30" for c in calls[:2])
    assert all(c[c.index("--episodes") + 1] == "16" and c[c.index("--max-seconds") + 1] == "20" for c in calls[2:])
    r = result["ratio_supertrack_over_ppo"]
    assert r["normalized_episode_length"] == pytest.approx(3.0)
    assert r["survival_10s"] is None  # PPO's is 0: no ratio
    assert r["pos_err_l_m"] == pytest.approx(0.5) and r["pos_err_w_m"] == pytest.approx(2.0)
    assert r["rot_err_rad"] == pytest.approx(0.25)
    assert result["supertrack"]["iterations"] == 7 and result["ppo"]["samples"] == 700
    assert Path(result["compare_png"]).stat().st_size > 0 and result["cpu"]


def test_a_finished_training_is_not_run_again(calls: list[list[str]], tmp_path: Path):
    cmp.compare("deepmimic:walk", 1, 0, tmp_path, progress=lambda m: None)
    calls.clear()
    messages: list[str] = []
    cmp.compare("deepmimic:walk", 1, 0, tmp_path, progress=messages.append)
    assert [c[3] for c in calls] == ["eval", "eval"]
    assert any("already trained" in m for m in messages)


def test_an_unfinished_run_is_not_overwritten(calls: list[list[str]], tmp_path: Path):
    (tmp_path / "supertrack").mkdir()
    (tmp_path / "supertrack" / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(SupertrackError, match="unfinished run"):
        cmp.compare("deepmimic:walk", 1, 0, tmp_path, progress=lambda m: None)
    assert calls == []


def test_a_folder_of_other_settings_or_fewer_minutes_is_refused(calls: list[list[str]], tmp_path: Path):
    """A comparison's folder trained under a preset that has changed since (here: another world-model
    learning rate in its config.yaml), or for fewer minutes than asked, is an error naming why; nothing runs."""
    cmp.compare("deepmimic:walk", 1, 0, tmp_path, progress=lambda m: None)
    calls.clear()
    with pytest.raises(SupertrackError, match="trained for 1.0 min, not the 2 asked for"):
        cmp.compare("deepmimic:walk", 2, 0, tmp_path, progress=lambda m: None)
    saved = tmp_path / "supertrack" / "config.yaml"
    old = st_config.load_yaml(saved)
    old.world_model.lr = 1e-3
    st_config.save_yaml(old, saved)
    with pytest.raises(SupertrackError, match=r"world_model\.lr: 0\.001 -> 0\.003.*pass another --out"):
        cmp.compare("deepmimic:walk", 1, 0, tmp_path, progress=lambda m: None)
    assert calls == []
    other = tmp_path / "other"
    cmp.compare("deepmimic:walk", 1, 0, other, progress=lambda m: None)
    calls.clear()
    cfg = ppo_config.load_yaml(other / "ppo" / "config.yaml")
    cfg.gamma = 0.9
    st_config.save_yaml(cfg, other / "ppo" / "config.yaml")
    with pytest.raises(SupertrackError, match=r"gamma: 0\.9 -> 0\.99"):  # PPO's folder is checked too
        cmp.compare("deepmimic:walk", 1, 0, other, progress=lambda m: None)
    assert calls == []


def test_a_failing_step_stops_the_comparison(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    seen: list[list[str]] = []
    monkeypatch.setattr(cmp, "_start", lambda cmd: FakeProcess(cmd, seen, "baseline"))
    with pytest.raises(SupertrackError, match="failed with exit status 1"):
        cmp.compare("deepmimic:walk", 1, 0, tmp_path, progress=lambda m: None)
    assert (tmp_path / "supertrack.done.json").exists() and not (tmp_path / "ppo.done.json").exists()


def test_ratio_is_undefined_against_zero():
    assert cmp.ratio(1.0, 2.0) == 0.5
    assert cmp.ratio(1.0, 0.0) is None and cmp.ratio(None, 1.0) is None
