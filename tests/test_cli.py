"""Tests of the command line: bad input is one 'supertrack: error:' line with exit status 2; --json output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY_TRAIN, chain_bvh_text

from supertrack.cli import main
from supertrack.learn.config import load_yaml


def bvh_text(frames: int = 11, frame_time: float = 1.0 / 30.0, values: list[str] | None = None,
             declared: int | None = None) -> str:
    """A 3-joint chain (Hips -> Spine -> Head, 170 cm tall, Y up) with ``frames`` frame lines of 9 values.

    ``values`` replaces the last frame's values; ``declared`` is the frame count written in the header.
    """
    rows = [[f"{2.0 * i:g}", "90", "0", "0", "0", "0", f"{i:g}", "0", "0"] for i in range(frames)]
    if values is not None:
        rows[-1] = values
    return chain_bvh_text(rows, repr(frame_time), declared=declared)


def expect_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run the CLI, assert exit status 2 and exactly one stderr line 'supertrack: error: ...'; that line."""
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("supertrack: error:"), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(autouse=True)
def no_downloads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """DeepMimic data from an empty folder and the cache in tmp_path, so nothing is ever fetched."""
    empty = tmp_path / "no_data"
    empty.mkdir()
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(empty))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return empty


def test_inspect_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """data inspect of a path that does not exist is a clean error naming it."""
    line = expect_error(capsys, ["data", "inspect", str(tmp_path / "nothing.bvh")])
    assert "nothing.bvh" in line


def test_inspect_truncated_bvh(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """A BVH file with fewer frame lines than it declares is a clean error naming the file."""
    path = tmp_path / "cut.bvh"
    path.write_text(bvh_text(frames=5, declared=9))
    line = expect_error(capsys, ["data", "inspect", str(path)])
    assert "cut.bvh" in line and "expected 9 frames" in line


def test_inspect_bvh_with_nan(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """A BVH frame holding NaN is a clean error naming the file."""
    path = tmp_path / "nan.bvh"
    path.write_text(bvh_text(values=["0", "90", "0", "0", "nan", "0", "0", "0", "0"]))
    line = expect_error(capsys, ["data", "inspect", str(path)])
    assert "nan.bvh" in line and "nan" in line.lower()


def test_eval_of_a_folder_that_is_not_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """eval of an existing folder without config.yaml and checkpoint.pt is a clean error."""
    folder = tmp_path / "not_a_run"
    folder.mkdir()
    line = expect_error(capsys, ["eval", str(folder)])
    assert "not a run folder" in line


def test_train_resume_on_an_empty_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """train --resume with an --out holding no run is a clean error and writes nothing there."""
    out = tmp_path / "empty_run"
    out.mkdir()
    expect_error(capsys, ["train", "--resume", "--out", str(out), "--iterations", "1"])
    assert list(out.iterdir()) == []


def test_unknown_deepmimic_clip(capsys: pytest.CaptureFixture[str], no_downloads: Path):
    """deepmimic:nosuchclip is a clean error naming the clip, without any download."""
    line = expect_error(capsys, ["data", "inspect", "deepmimic:nosuchclip"])
    assert "nosuchclip" in line
    assert list(no_downloads.iterdir()) == [] and not (no_downloads.parent / "cache").exists()


def test_unknown_deepmimic_clip_with_data_present(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]):
    """With a data folder holding one clip, an unknown clip name is still a clean error."""
    data = tmp_path / "dm"
    data.mkdir()
    (data / "humanoid3d_walk.txt").write_text('{"Loop": "wrap", "Frames": []}')
    (data / "humanoid3d_character.txt").write_text("{}")
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(data))
    line = expect_error(capsys, ["data", "inspect", "deepmimic:nosuchclip"])
    assert "nosuchclip" in line


def test_inspect_json_of_a_synthetic_bvh(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """data inspect --json prints a JSON object as its last stdout line: 11 frames at 30 fps are 21 at 60 Hz."""
    path = tmp_path / "walk.bvh"
    path.write_text(bvh_text(frames=11, frame_time=1.0 / 30.0))
    assert main(["data", "inspect", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    last = json.loads(out.strip().splitlines()[-1])
    assert isinstance(last, dict) and last["kind"] == "bvh" and last["total_frames_60hz"] == 21
    (clip,) = last["clips"]
    assert clip["clip"] == "walk" and clip["frames_60hz"] == 21 and clip["source_fps"] == 30.0
    assert clip["joints"] == 3 and clip["units"] == "cm" and not clip["cyclic"]
    assert clip["duration_s"] == pytest.approx(1 / 3, abs=1e-3)


LAFAN1 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lafan1"


@pytest.mark.skipif(not LAFAN1.exists(), reason="needs the shared LaFAN1 takes")
def test_a_library_run_evaluates_per_clip_and_on_other_takes(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """Train on three spans of two LaFAN1 takes (cut with #seconds=), then `eval --per-clip --json` reports each
    span, the weighted overall and the tags two of them share, and writes per_clip.png; `--data` with another
    take of the same skeleton says so (and keeps the run's own plot names); `--checkpoint best` before a best.pt
    exists is one clear error."""
    run = tmp_path / "run"
    takes = [f"{LAFAN1 / 'walk4_subject1.bvh'}#seconds=0-6", f"{LAFAN1 / 'dance1_subject1.bvh'}#seconds=10-12",
             f"{LAFAN1 / 'walk4_subject1.bvh'}#seconds=6-7#tag=Mine"]
    assert main(["train", "--data", *takes, "--iterations", "2", "--out", str(run),
                 *[a for s in TINY_TRAIN for a in ("--set", s)]]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--per-clip", "--episodes", "2", "--max-seconds", "1", "--json"]) == 0
    out = capsys.readouterr().out
    res = json.loads(out.strip().splitlines()[-1])
    assert [r["clip"] for r in res["per_clip"]] == ["walk4_subject1[0-6s]", "dance1_subject1[10-12s]",
                                                    "walk4_subject1[6-7s]"]
    w = [r["weight"] for r in res["per_clip"]]
    assert w == pytest.approx([6.0, 2.0, 1.0], abs=0.02)
    # walk and walk4 are two of the three spans' (mine and dance one's: their rows; lafan1 all three: overall).
    assert set(res["per_tag"]) == {"walk", "walk4", "walk4_subject1"} and res["per_tag"]["walk"]["clips"] == 2
    walk = [r for r in res["per_clip"] if r["clip"].startswith("walk")]
    assert res["per_tag"]["walk"]["normalized_episode_length"] == pytest.approx(
        (6 * walk[0]["normalized_episode_length"] + walk[1]["normalized_episode_length"]) / 7, abs=2e-3)
    assert "tag walk " in out
    expected = sum(wi * r["normalized_episode_length"] for wi, r in zip(w, res["per_clip"], strict=True)) / sum(w)
    assert res["overall"]["normalized_episode_length"] == pytest.approx(expected, abs=1e-3)
    assert Path(res["per_clip_png"]) == run / "per_clip.png" and (run / "per_clip.png").stat().st_size > 0
    other = f"{LAFAN1 / 'aiming1_subject1.bvh'}#seconds=0-3"
    assert main(["eval", str(run), "--data", other, "--episodes", "2", "--max-seconds", "1", "--json"]) == 0
    out = capsys.readouterr().out
    res = json.loads(out.strip().splitlines()[-1])
    assert "is not the data" in res["data_note"] and "same skeleton (22 joints)" in res["data_note"]
    assert out.startswith("note: ") and Path(res["survival_png"]).name.startswith("survival_")
    assert not (run / "survival.png").exists()
    line = expect_error(capsys, ["eval", str(run), "--checkpoint", "best"])
    assert "kept no best.pt" in line


def test_a_bad_data_spec_option_is_one_error_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    """A data spec whose options are wrong is one error line naming the option."""
    path = tmp_path / "a.bvh"
    path.write_text(bvh_text())
    line = expect_error(capsys, ["data", "inspect", f"{path}#frames=1-2"])
    assert "#frames=1-2" in line and "known: #exclude=..., #seconds=..." in line


def test_a_bad_set_value_is_one_error_line_naming_the_key(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    """Through the real entry point: a misspelt boolean and an integer that does not parse, exit 2."""
    line = expect_error(capsys, ["train", "--iterations", "1", "--out", str(tmp_path / "r"), "--set", "bf16=ture"])
    assert "'bf16' takes true or false, not 'ture'" in line
    line = expect_error(capsys, ["train", "--iterations", "1", "--out", str(tmp_path / "r"),
                                 "--set", "gym.characters=lots"])
    assert "'gym.characters' takes an integer" in line
    assert not (tmp_path / "r").exists()



def test_the_steered_controller_takes_no_clip(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    """render and view --control track the controller, not a clip: --clip with it is one error line, exit 2
    (--ghost is taken: the controller's pose is drawn there)."""
    run = str(tmp_path / "run")
    for argv in (["render", run, "--out", str(tmp_path / "x.mp4")], ["view", run]):
        line = expect_error(capsys, [*argv, "--control", "db", "--clip", "walk", "--ghost", "world"])
        assert "--control" in line and "--clip" in line and "--ghost" not in line


DEEPMIMIC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "deepmimic"


@pytest.mark.skipif(not DEEPMIMIC.exists(), reason="needs the shared DeepMimic data")
def test_resume_refuses_what_the_run_fixed_and_new_network_sizes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]):
    """train --resume with --data / --seed is refused, naming them; a resumed --set that changes the network
    sizes is one error line, not a traceback; a plain resume goes on."""
    monkeypatch.setenv("SUPERTRACK_DATA_DIR", str(DEEPMIMIC))
    run = tmp_path / "run"
    tiny = [a for s in TINY_TRAIN for a in ("--set", s)]
    assert main(["train", "--iterations", "1", "--out", str(run), *tiny]) == 0
    line = expect_error(capsys, ["train", "--resume", "--out", str(run), "--iterations", "1", "--data",
                                 "deepmimic:run", "--seed", "3"])
    assert "--data, --seed cannot change it" in line
    line = expect_error(capsys, ["train", "--resume", "--out", str(run), "--iterations", "1", "--set",
                                 "data=deepmimic:run", "--set", "gym.characters=4"])
    assert "--set data=deepmimic:run, --set gym.characters=4 cannot change it" in line
    line = expect_error(capsys, ["train", "--resume", "--out", str(run), "--iterations", "1", "--set",
                                 "policy.net.units=64"])
    assert "a resumed run keeps its network sizes" in line and "policy 3 x 32" in line
    line = expect_error(capsys, ["train", "--resume", "--out", str(run), "--iterations", "1", "--init-from", str(run)])
    assert "--init-from and --freeze start one" in line
    assert main(["train", "--resume", "--out", str(run), "--iterations", "1"]) == 0
    # A new run started from this one (transfer): its config.yaml says where from and what is frozen.
    assert main(["train", "--iterations", "1", "--out", str(tmp_path / "tuned"), "--init-from", str(run),
                 "--freeze", "policy-body", *tiny]) == 0
    saved = load_yaml(tmp_path / "tuned" / "config.yaml")
    assert saved.init_from == str(run.resolve()) and saved.freeze == "policy-body"


def test_data_tags_name_files_and_folders_after_the_data():
    """The short tag that plot files of other data get: the spec's file or folder stem and its options,
    in characters a file name may hold."""
    from supertrack.cli import _data_tag

    assert _data_tag("deepmimic:walk") == "deepmimic_walk"
    assert _data_tag("deepmimic:walk,run") == "deepmimic_walk_run"
    assert _data_tag("../shared/data/lafan1") == "lafan1"
    assert _data_tag("../shared/data/lafan1#exclude=obstacles") == "lafan1_exclude_obstacles"
    assert _data_tag("takes/dance1_subject1.bvh#seconds=0-30") == "dance1_subject1_seconds_0-30"


def test_ray_address_needs_gatherers_and_ray_is_not_imported_without_them(capsys: pytest.CaptureFixture[str]):
    assert main(["train", "--ray-address", "auto", "--iterations", "1"]) == 2
    assert "give --gatherers N too" in capsys.readouterr().err
    code = ("import sys, supertrack.cli, supertrack.learn.trainer, supertrack.learn.collector; "
            "print('ray' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "False\n"


def test_the_demo_hands_each_command_every_flag_it_reads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]):
    """`supertrack demo` runs train, eval (trained, then plain PD) and render with the arguments their own command
    lines would give, every flag's default included: a flag added to train (--gatherers, --terrain ...) must not
    break the README's first command (it once did: the demo's hand-built arguments lacked ray_address)."""
    import supertrack.cli as cli
    import supertrack.mocap.database as database

    calls: list[tuple[str, dict]] = []
    for name in ("cmd_train", "cmd_eval", "cmd_render"):
        monkeypatch.setattr(cli, name, lambda args, name=name: calls.append((name, vars(args))))
    monkeypatch.setattr(database, "load_database", lambda spec: calls.append(("load_database", {"spec": spec})))
    out = str(tmp_path / "demo")
    assert main(["demo", "--out", out, "--minutes", "3"]) == 0
    assert calls.pop(0) == ("load_database", {"spec": cli.DEFAULT_DATA})
    assert [n for n, _ in calls] == ["cmd_train", "cmd_eval", "cmd_eval", "cmd_render"]
    parser = cli.build_parser()
    full = {"cmd_train": ["train"], "cmd_eval": ["eval", out], "cmd_render": ["render", out, "--out", "x.mp4"]}
    for name, args in calls:
        assert set(args) == set(vars(parser.parse_args(full[name]))), name
    train, trained, zero, render = (a for _, a in calls)
    assert 2.99 < train["minutes"] <= 3 and train["preset"] == "cpu" and train["out"] == out and train["seed"] == 0
    assert train["data"] == [cli.DEFAULT_DATA] or train["data"] == cli.DEFAULT_DATA
    assert trained["policy"] == "trained" and zero["policy"] == "zero" and zero["no_plots"] and not trained["no_plots"]
    assert trained["episodes"] == 32 and trained["max_seconds"] == 10.0
    assert render["out"] == str(Path(out) / "tracking.mp4") and render["seconds"] == 8.0


def test_the_demos_minutes_count_from_its_start(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]):
    """The demo's --minutes run from its start: the data's first fetch comes out of the training's minutes, and
    a fetch that leaves no time to train is an error that says so (nothing is trained)."""
    import time

    import supertrack.cli as cli
    import supertrack.mocap.database as database

    clock = [1000.0]
    monkeypatch.setattr(time, "time", lambda: clock[0])
    trained: list[float] = []
    monkeypatch.setattr(cli, "cmd_train", lambda args: trained.append(args.minutes))
    for name in ("cmd_eval", "cmd_render"):
        monkeypatch.setattr(cli, name, lambda args: None)
    fetch_s = [60.0]
    monkeypatch.setattr(database, "load_database", lambda spec: clock.__setitem__(0, clock[0] + fetch_s[0]))
    assert main(["demo", "--out", str(tmp_path / "a"), "--minutes", "3"]) == 0
    assert trained == [pytest.approx(2.0)]
    fetch_s[0] = 170.0
    assert main(["demo", "--out", str(tmp_path / "b"), "--minutes", "3"]) == 2
    assert trained == [pytest.approx(2.0)]
    assert "fetching deepmimic:walk took 2.8 of the demo's 3 minutes" in capsys.readouterr().err
