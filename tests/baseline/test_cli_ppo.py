"""``supertrack baseline ppo`` on the DeepMimic walk (shared data): a run folder that eval, render and
export take; the world-model commands refuse it with one clear line; bad settings are refused."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

from supertrack.cli import main
from supertrack.eval.run import open_run

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
TINY = ["--set", "gym.characters=16", "--set", "gym.threads=1", "--set", "gym.compile=false",
        "--set", "samples_per_update=256", "--set", "batch=128", "--set", "calibration_steps=10",
        "--set", "threads=1"]


def last_json(capsys: pytest.CaptureFixture[str]) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("supertrack: error:")
    return err[0]


@pytest.mark.skipif(not SHARED_DATA.exists(), reason="needs the shared motion data")
def test_a_ppo_run_is_a_run_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]):
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(SHARED_DATA / "deepmimic"))
    run = tmp_path / "ppo"
    assert main(["baseline", "ppo", "--iterations", "1", "--out", str(run), "--json", *TINY]) == 0
    assert last_json(capsys)["iterations"] == 1
    opened = open_run(run)
    assert opened.algorithm == "ppo" and opened.config.policy.net.layers == 2 and opened.models.world_model is None
    assert main(["eval", str(run), "--episodes", "2", "--max-seconds", "1", "--json"]) == 0
    assert last_json(capsys)["episodes"] == 2 and (run / "training.png").exists()
    assert main(["render", str(run), "--out", str(tmp_path / "ppo.gif"), "--seconds", "0.1"]) == 0
    capsys.readouterr()
    with socket.socket() as sock:  # a free port for the viewer's page
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    assert main(["view", str(run), "--seconds", "1", "--host", "127.0.0.1", "--port", str(port)]) == 0
    out = capsys.readouterr().out
    assert f"http://localhost:{port}" in out and "view: stopped after" in out
    assert main(["export", str(run), "--out", str(tmp_path / "exp" / "policy.onnx"), "--json"]) == 0
    assert last_json(capsys)["bodies"] == opened.character.body_names
    assert "no world model" in error_line(capsys, ["render-world-model", str(run), "--out", str(tmp_path / "w.png")])
    assert "no world model" in error_line(capsys, ["bench", "world-model", str(run)])
    assert "already holds a run" in error_line(capsys, ["baseline", "ppo", "--iterations", "1", "--out", str(run)])


def test_bad_settings_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    out = str(tmp_path / "x")
    assert "give a budget" in error_line(capsys, ["baseline", "ppo", "--out", out])
    assert "unknown setting" in error_line(capsys, ["baseline", "ppo", "--minutes", "1", "--out", out,
                                                    "--set", "nope=1"])
    assert "no config.yaml" in error_line(capsys, ["baseline", "ppo", "--minutes", "1", "--out", out, "--resume"])
